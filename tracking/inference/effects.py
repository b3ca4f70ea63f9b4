"""A claim's measured effect: a difference, its standard error and t reference, and how the
error would shrink with more seeds.

One estimator per kind of row (the rule is stated in ``tracking.inference.verdicts``):

* ``paired_difference``, one task whose compared settings ran the same seeds on the same data
  (runs of one seed start from the same weights and draw the same batches, so a seed's two
  scores share its luck): the mean of the seeds' differences, a t interval with n - 1
  degrees of freedom;
* ``welch_difference``, one task otherwise: the difference of the means, Welch's t;
* ``tasks_difference``, several tasks: the mean of the task-level differences, a t interval
  over the T tasks (T - 1 degrees of freedom). The tasks are the units, so the interval holds
  the seeds' noise and how the effect varies from task to task; where every task shows the
  same difference it falls back to the tasks' own errors (Satterthwaite's degrees of freedom).

``Effect.error_at(n)`` gives the standard error and degrees of freedom at n seeds per setting
for the observed spread, which ``tracking.inference.power`` turns into the seeds a row needs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import t as student_t

__all__ = ["Effect", "paired_difference", "satterthwaite_df", "tasks_difference",
           "welch_df", "welch_difference"]

PAIRED, WELCH, OVER_TASKS, FIXED_TASKS = ("paired t", "Welch t", "t over tasks",
                                          "t over tasks' own errors")
ErrorAt = Callable[[int], tuple[float, float]]  # seeds per setting -> (standard error, df)


@dataclass(frozen=True)
class Effect:
    point: float
    se: float  # standard error (0: every difference the same)
    df: float  # degrees of freedom of the t reference (0: too few seeds for an interval)
    seeds: int  # seeds per setting (the fewest of either side, over the tasks it pools)
    method: str  # paired t | Welch t | t over tasks | t over tasks' own errors
    error_at: ErrorAt | None = field(default=None, compare=False, repr=False)
    confidence: float = 0.95

    @property
    def half_width(self) -> float:
        if not self.df > 0:
            return math.inf
        return float(student_t.ppf(1 - (1 - self.confidence) / 2, self.df) * self.se)

    @property
    def low(self) -> float:
        return self.point - self.half_width

    @property
    def high(self) -> float:
        return self.point + self.half_width

    def scaled(self, factor: float) -> Effect:
        """The same effect in units ``factor`` times these (Maze2D's goals to its 0-100)."""
        error_at = self.error_at

        def scaled_error(n: int) -> tuple[float, float]:
            assert error_at is not None
            se, df = error_at(n)
            return factor * se, df

        return replace(self, point=factor * self.point, se=factor * self.se,
                       error_at=None if error_at is None else scaled_error)

    def p_above(self, value: float) -> float:
        """One-sided p-value against "the effect is at most ``value``"."""
        return self._tail(self.point - value)

    def p_below(self, value: float) -> float:
        """One-sided p-value against "the effect is at least ``value``"."""
        return self._tail(value - self.point)

    def _tail(self, distance: float) -> float:
        if not self.df > 0:
            return 1.0
        if self.se == 0:
            return 0.0 if distance > 0 else 1.0
        return float(student_t.sf(distance / self.se, self.df))


def welch_df(va: float, na: int, vb: float, nb: int) -> float:
    """Welch-Satterthwaite degrees of freedom of mean(a) - mean(b) (sample variances va, vb)."""
    se2 = va / na + vb / nb
    if se2 == 0:
        return float(min(na, nb) - 1)
    return se2**2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))


def satterthwaite_df(variances: Sequence[float], dfs: Sequence[float]) -> float:
    """Degrees of freedom of a sum of independent variance estimates, each with its own."""
    total = sum(variances)
    spread = sum(v**2 / d for v, d in zip(variances, dfs, strict=True) if v > 0)
    return total**2 / spread if spread > 0 else 0.0


def welch_difference(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> Effect:
    """mean(a) - mean(b) with Welch's t; no interval (df 0) with fewer than 2 seeds a side."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    point, seeds = float(x.mean() - y.mean()), min(x.size, y.size)
    if seeds < 2:
        return Effect(point, math.inf, 0.0, seeds, WELCH, confidence=confidence)
    va, vb = float(x.var(ddof=1)), float(y.var(ddof=1))

    def error_at(n: int) -> tuple[float, float]:  # both settings at n seeds, these variances
        return math.sqrt((va + vb) / n), welch_df(va, n, vb, n)

    return Effect(point, math.sqrt(va / x.size + vb / y.size), welch_df(va, x.size, vb, y.size),
                  seeds, WELCH, error_at, confidence)


def paired_difference(differences: Sequence[float], confidence: float = 0.95) -> Effect:
    """The mean of per-seed differences A - B, a t interval with n - 1 df."""
    d = np.asarray(differences, dtype=float)
    n = d.size
    if n < 2:
        return Effect(float(d.mean()), math.inf, 0.0, n, PAIRED, confidence=confidence)
    sd = float(d.std(ddof=1))
    return Effect(float(d.mean()), sd / math.sqrt(n), n - 1.0, n, PAIRED,
                  lambda m: (sd / math.sqrt(m), m - 1.0), confidence)


def tasks_difference(per_task: Sequence[Effect], confidence: float = 0.95) -> Effect:
    """The mean over tasks of ``per_task``'s points with a t interval over the tasks; with
    fewer than 2 tasks, or a task without an interval, none (df 0)."""
    points = np.array([e.point for e in per_task], dtype=float)
    tasks, seeds = points.size, min(e.seeds for e in per_task)
    point = float(points.mean())
    if tasks < 2 or any(not e.df > 0 for e in per_task):
        return Effect(point, math.inf, 0.0, seeds, OVER_TASKS, confidence=confidence)
    # each task's error variance at one seed, and the spread of the true effects over tasks
    one_seed = [e.se**2 * e.seeds for e in per_task]
    within = float(np.mean(one_seed))
    spread = float(points.var(ddof=1))
    if spread == 0:  # every task the same difference: the tasks' own errors
        variances = [e.se**2 for e in per_task]
        se = math.sqrt(sum(variances)) / tasks
        df = satterthwaite_df(variances, [e.df for e in per_task])
        return Effect(point, se, df, seeds, FIXED_TASKS, None, confidence)
    between = max(0.0, spread - within / seeds)

    def error_at(n: int) -> tuple[float, float]:
        return math.sqrt((between + within / n) / tasks), tasks - 1.0

    return Effect(point, math.sqrt(spread / tasks), tasks - 1.0, seeds, OVER_TASKS, error_at,
                  confidence)
