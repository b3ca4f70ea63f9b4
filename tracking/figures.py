"""Figure 3 (training curves, mean ± std over seeds) and Figure 4 (score against σ) as PNG.

Uses matplotlib's object API (no pyplot, no display): safe in a headless driver process.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from preforl.catalog import get_spec
from tracking.results import RunResult
from tracking.tables import PAPER_NAMES, mean_std

__all__ = ["panel_grid", "save_figure", "sigma_effect", "training_curves"]

_COLOURS = {"preforl": "tab:blue", "bc": "tab:orange", "cpl": "tab:green"}
_ORDER = {algo: i for i, algo in enumerate(_COLOURS)}


def training_curves(results: list[RunResult], suite: str, path: Path) -> Path | None:
    """Figure 3 for one suite: one panel per task, a line per algorithm (mean over seeds at
    each evaluated step) with a band of ± one std; None when the suite has no main-table runs."""
    runs = [r for r in results if r.suite == suite and r.ablation == "none"]
    if not runs:
        return None
    tasks = get_spec(suite).in_task_order(r.task for r in runs)  # minari's: dataset ids
    fig, axes = panel_grid(len(tasks))
    for ax, task in zip(axes, tasks, strict=False):
        groups: dict[tuple[str, str], list[RunResult]] = defaultdict(list)
        for run in runs:
            if run.task == task:
                groups[(run.algo, run.setting())].append(run)
        for (algo, setting), group in sorted(groups.items(),
                                             key=lambda item: (_ORDER.get(item[0][0], 9), item[0])):
            steps, mean, std = _mean_curve(group)
            colour = _COLOURS.get(algo) if len({a for a, _ in groups}) == len(groups) else None
            name = PAPER_NAMES.get(algo, algo) + (f" [{setting}]" if setting else "")
            line, = ax.plot(steps, mean, color=colour, marker="o", markersize=3,
                            label=f"{name} ({len(group)} seeds)")
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2,
                            linewidth=0)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("gradient steps", fontsize=8)
        ax.set_ylabel(get_spec(suite).score_label, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    fig.suptitle(f"Figure 3: training curves, {suite} (mean ± std over seeds)", fontsize=10)
    return save_figure(fig, path)


def sigma_effect(results: list[RunResult], path: Path) -> Path | None:
    """Figure 4: final score against σ (as % of the action range), one panel per suite, a line
    per task with ± std error bars; None without σ-ablation runs."""
    runs = [r for r in results if r.ablation == "sigma" and r.algo == "preforl" and "sigma" in r.params]
    if not runs:
        return None
    suites = sorted({r.suite for r in runs}, key=lambda s: (s != "metaworld", s))
    fig, axes = panel_grid(len(suites), columns=2)
    for ax, suite in zip(axes, suites, strict=False):
        sigmas = sorted({float(r.params["sigma"]) for r in runs if r.suite == suite})
        for task in get_spec(suite).in_task_order(r.task for r in runs if r.suite == suite):
            points = defaultdict(list)
            for run in runs:
                if run.suite == suite and run.task == task:
                    points[float(run.params["sigma"])].append(run.score)
            swept = sorted(points)
            means, stds = zip(*(mean_std(points[s]) for s in swept), strict=True)
            ax.errorbar([sigmas.index(s) for s in swept], means, yerr=stds, marker="o",
                        capsize=3, label=task)
        ax.set_xticks(range(len(sigmas)), [f"{100 * s:g}%" for s in sigmas])
        ax.set_xlabel("σ (% of the action range)", fontsize=8)
        ax.set_ylabel(get_spec(suite).score_label, fontsize=8)
        ax.set_title(suite, fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle("Figure 4: effect of the noise level σ (mean ± std over seeds)", fontsize=10)
    return save_figure(fig, path)


def _mean_curve(runs: list[RunResult]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std over the runs that evaluated each step (seeds may have stopped early)."""
    values: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        for step, score in run.curve:
            values[step].append(score)
    steps = np.array(sorted(values))
    means, stds = zip(*(mean_std(values[s]) for s in steps), strict=True)
    return steps, np.array(means), np.array(stds)


def panel_grid(panels: int, columns: int = 4) -> tuple[Figure, list]:
    columns = min(columns, panels)
    rows = math.ceil(panels / columns)
    fig = Figure(figsize=(max(3.6 * columns, 6.5), 2.9 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, columns, squeeze=False).ravel().tolist()
    for ax in axes[panels:]:
        ax.set_visible(False)
    return fig, axes


def save_figure(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    return path
