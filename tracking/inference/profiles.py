"""Score distributions beside the tables, by the practice of Agarwal et al. (2021) (``rliable``).

* **Performance profile**: for each threshold τ, the fraction of runs whose final score is
  above τ, averaged over tasks (each task counts the same however many runs it has), with a
  95% stratified-bootstrap band: runs resampled within each task, one set of resamples for
  every τ, and the percentile band at each τ.
* **IQM over training**: at each evaluated step, the interquartile mean of the runs' scores
  there (pooled over tasks) with a 95% stratified-bootstrap interval; a task whose runs have no
  score at a step sits that step out.

The resampling is ``tracking.inference.aggregates.stratified_bootstrap``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from tracking.inference.aggregates import Seed, TaskScores, iqm, stratified_bootstrap, stratified_bootstrap_ci

__all__ = ["iqm_curve", "performance_profile"]

Curve = Sequence[tuple[int, float]]


def _fraction_above(columns: Sequence[np.ndarray], taus: np.ndarray) -> np.ndarray:
    per_task = [1.0 - np.searchsorted(np.sort(col), taus, side="right") / col.size
                for col in columns]
    return np.mean(per_task, axis=0)


def performance_profile(scores: TaskScores, taus: Sequence[float] | np.ndarray, *,
                        reps: int = 2000, confidence: float = 0.95,
                        seed: Seed = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(fraction, low, high)`` at each τ of ``taus``: the fraction of runs scoring above τ
    (mean over tasks) and its stratified-bootstrap band."""
    grid = np.asarray(taus, dtype=float)
    boot = stratified_bootstrap(scores, lambda cols: _fraction_above(cols, grid), reps, seed)
    alpha = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(boot, [alpha, 100.0 - alpha], axis=0)
    point = _fraction_above([np.asarray(v, dtype=float) for v in scores.values()], grid)
    return point, low, high


def iqm_curve(curves: Mapping[str, Sequence[Curve]], *, reps: int = 2000, confidence: float = 0.95,
              seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(steps, iqm, low, high)``: ``curves`` maps a task to its runs' (step, score) curves."""
    steps = sorted({step for runs in curves.values() for curve in runs for step, _ in curve})
    rows = []
    for step in steps:
        at = {task: [score for curve in runs for s, score in curve if s == step]
              for task, runs in curves.items()}
        rows.append(stratified_bootstrap_ci({t: v for t, v in at.items() if v}, iqm, reps,
                                            confidence, seed))
    point, low, high = np.array(rows, dtype=float).reshape(-1, 3).T
    return np.array(steps, dtype=int), point, low, high
