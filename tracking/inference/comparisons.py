"""PREFORL against each baseline of a main table, by the practice of Agarwal et al. (2021):
IQM with a 95% stratified-bootstrap interval per algorithm, and P(PREFORL > baseline), over
the tasks that both have runs for (``tracking.inference.aggregates``)."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

from preforl.catalog import get_spec
from tracking.inference.aggregates import compare
from tracking.results import RunResult
from tracking.tables import PAPER_NAMES, TABLES

__all__ = ["Comparison", "build_comparisons"]


@dataclass(frozen=True)
class Comparison:
    table: int
    suite: str
    baseline: str
    setting: str  # PREFORL's swept values ("" for none)
    tasks: tuple[str, ...]
    preforl_runs: int
    baseline_runs: int
    preforl_iqm: tuple[float, float, float]  # point, low, high
    baseline_iqm: tuple[float, float, float]
    improvement: tuple[float, float, float]  # P(PREFORL > baseline): point, low, high


def build_comparisons(results: list[RunResult], *, reps: int = 2000, seed: int = 0) -> list[Comparison]:
    """One comparison per main table, baseline and PREFORL setting (swept values); a baseline
    is taken with the same setting where it has one, else its runs without a setting."""
    out = []
    for spec in TABLES:
        if spec.param:
            continue
        scores: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for run in results:
            if run.suite == spec.suite and run.ablation == spec.ablation and run.algo in spec.algos:
                scores[(run.algo, run.setting())][run.task].append(run.score)
        for baseline in spec.algos[1:]:
            for algo, setting in sorted(k for k in scores if k[0] == "preforl"):
                ours = scores[(algo, setting)]
                theirs = scores.get((baseline, setting)) or scores.get((baseline, ""), {})
                common = [t for t in get_spec(spec.suite).tasks if t in ours and t in theirs]
                if not common:
                    continue
                found = compare({t: ours[t] for t in common}, {t: theirs[t] for t in common},
                                reps=reps, seed=seed)
                out.append(Comparison(
                    spec.number, spec.suite, PAPER_NAMES[baseline], setting, tuple(found["tasks"]),
                    found["preforl"]["runs"], found["baseline"]["runs"], _triple(found["preforl"]),
                    _triple(found["baseline"]), _triple(found["probability_of_improvement"], "point")))
    return out


def _triple(entry: dict, point: str = "iqm") -> tuple[float, float, float]:
    return entry[point], entry["low"], entry["high"]
