"""One PNG per claim and setting with runs: the performance profiles of the compared groups
(fraction of runs above each score, 95% bootstrap bands) and their IQM over training (95%
bootstrap intervals), from ``tracking.inference.profiles``; matplotlib's object API, no display."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from preforl.catalog import get_spec
from tracking.inference.contrasts import Contrast
from tracking.inference.profiles import iqm_curve, performance_profile
from tracking.results import RunResult

__all__ = ["claim_figures"]

_PROFILE_POINTS = 101


def claim_figures(contrasts: list[Contrast], out: Path, *, reps: int = 1000,
                  seed: int = 0) -> list[tuple[str, Path]]:
    """``(caption, png)`` for each claim and setting among ``contrasts``, in their order."""
    panels: dict[tuple, list[Contrast]] = defaultdict(list)
    for contrast in contrasts:
        panels[(contrast.claim.id, contrast.setting)].append(contrast)
    figures: list[tuple[str, Path]] = []
    numbers: dict[str, int] = defaultdict(int)
    for (claim_id, setting), group in panels.items():
        numbers[claim_id] += 1
        suffix = f"_{numbers[claim_id]}" if numbers[claim_id] > 1 else ""
        sides = _sides(group)
        names = " vs ".join(label.removesuffix(" (reference)") for label in sides)
        caption = (f"Claim {claim_id}: {names}, performance profile and IQM over training "
                   f"({setting.text('')})")
        path = out / f"claim_{claim_id}{suffix}.png"
        _draw(sides, setting.suite, caption, path, reps, seed)
        figures.append((caption, path))
    return figures


def _sides(group: list[Contrast]) -> dict[str, dict[str, list[RunResult]]]:
    """label -> task -> runs: A then B for superiority; the reference B first, then each A,
    for equivalence (B's runs gathered from every contrast: their tasks may differ)."""
    equivalence = group[0].claim.kind == "equivalence"
    tested = [(c.label_a, c.a) for c in group]
    references = [(c.label_b + (" (reference)" if equivalence else ""), c.b) for c in group]
    sides: dict[str, dict[str, dict[str, RunResult]]] = defaultdict(lambda: defaultdict(dict))
    for label, by_task in (references + tested if equivalence else tested + references):
        for task, runs in by_task.items():
            sides[label][task].update((r.run_id, r) for r in runs)
    return {label: {t: list(runs.values()) for t, runs in tasks.items()}
            for label, tasks in sides.items()}


def _draw(sides: dict[str, dict[str, list[RunResult]]], suite: str, caption: str, path: Path,
          reps: int, seed: int) -> None:
    scores = [r.score for tasks in sides.values() for runs in tasks.values() for r in runs]
    low, high = min(scores), max(scores)
    taus = np.linspace(low - 1 if low == high else low, high + 1 if low == high else high,
                       _PROFILE_POINTS)
    fig = Figure(figsize=(11, 3.8), layout="constrained")
    profile_ax, curve_ax = fig.subplots(1, 2)
    for label, tasks in sides.items():
        runs = sum(len(v) for v in tasks.values())
        name = f"{label} ({runs} runs, {len(tasks)} task{'s' if len(tasks) > 1 else ''})"
        fraction, band_low, band_high = performance_profile(
            {t: [r.score for r in v] for t, v in tasks.items()}, taus, reps=reps, seed=seed)
        line, = profile_ax.plot(taus, fraction, label=name)
        profile_ax.fill_between(taus, band_low, band_high, color=line.get_color(), alpha=0.2,
                                linewidth=0)
        steps, point, c_low, c_high = iqm_curve(
            {t: [r.curve for r in v] for t, v in tasks.items()}, reps=reps, seed=seed)
        curve_ax.plot(steps, point, color=line.get_color(), marker="o", markersize=3, label=name)
        curve_ax.fill_between(steps, c_low, c_high, color=line.get_color(), alpha=0.2,
                              linewidth=0)
    score = get_spec(suite).score_label
    profile_ax.set(xlabel=f"final {score} τ", ylabel="fraction of runs with score > τ",
                   ylim=(-0.02, 1.02))
    profile_ax.set_title("performance profile (95% bootstrap bands)", fontsize=9)
    curve_ax.set(xlabel="gradient steps", ylabel=f"IQM {score}")
    curve_ax.set_title("IQM over training (95% bootstrap intervals)", fontsize=9)
    for ax in (profile_ax, curve_ax):
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_fontsize(8)
        ax.yaxis.label.set_fontsize(8)
        ax.legend(fontsize=7)
    fig.suptitle(caption, fontsize=9)
    fig.savefig(path, dpi=110)
