"""A configuration's score over seeds (and tasks): what a search maximises and its report shows.

Each (task, seed) run's ``eval/score`` is first put on one scale per suite (``normalised``):
every suite's headline is already a 0-100 number (success %, or D4RL's normalized score)
except Maze2D's goals per episode, whose scale differs by maze; there a task's score is given
as a percentage of the paper's PREFORL result on that maze (Table 3: umaze 2.22, medium 0.67,
large 0.63 goals), so 100 means "as good as the paper" on every maze. The normalised scores of
all (task, seed) runs are pooled and reduced by ``mean`` or ``iqm`` (interquartile mean,
``tracking.inference.aggregates.iqm``); ``group_score_ci`` adds a 95% stratified-bootstrap interval (seeds
resampled within each task).

Used by the search trainable (``sweeps/search/grouped.py``, the objective its searcher sees) and by
the report's search section, so both compute the same number.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import cache

import numpy as np

from tracking.inference.aggregates import iqm, stratified_bootstrap_ci
from tracking.paper import table_cells

__all__ = ["STATISTICS", "group_score", "group_score_ci", "normalised"]

STATISTICS = ("mean", "iqm")


@cache
def _maze2d_reference() -> dict[str, float]:
    return {cell.task: cell.mean for cell in table_cells(3) if cell.method == "PREFORL"}


def normalised(suite: str, task: str, score: float) -> float:
    """``score`` on its suite's common 0-100 scale (module docstring)."""
    if suite == "maze2d":
        reference = _maze2d_reference().get(task)
        if reference:
            return 100.0 * score / reference
    return float(score)


def _statistic(name: str):
    if name not in STATISTICS:
        raise ValueError(f"unknown statistic {name!r}; valid: {', '.join(STATISTICS)}")
    if name == "iqm":
        return iqm
    return lambda columns: float(np.mean(np.concatenate(columns)))


def _columns(suite: str, scores: Mapping[str, Sequence[float]]) -> list[np.ndarray]:
    return [np.array([normalised(suite, task, s) for s in values], dtype=float)
            for task, values in scores.items() if len(values)]


def group_score(suite: str, scores: Mapping[str, Sequence[float]], statistic: str = "mean"
                ) -> float:
    """The mean or IQM of the normalised scores of every run; ``scores`` maps a task to its
    seeds' scores."""
    columns = _columns(suite, scores)
    if not columns:
        raise ValueError("no scores")
    return float(_statistic(statistic)(columns))


def group_score_ci(suite: str, scores: Mapping[str, Sequence[float]], statistic: str = "mean",
                   reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """``(point, low, high)``: ``group_score`` and its 95% stratified-bootstrap interval."""
    return stratified_bootstrap_ci(_columns(suite, scores), _statistic(statistic), reps=reps,
                                   seed=seed)
