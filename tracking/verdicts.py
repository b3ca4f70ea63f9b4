"""The verdict rule: a claim's measured effect, its 95% confidence interval, and what they decide.

An ``Effect`` is a measured difference (or probability of improvement) with its interval, the
seeds per setting it came from, and how the interval's half-width would shrink with more
seeds at the observed spread. ``superiority`` and ``equivalence`` apply the rule that
``RULE`` states in words (the report prints it):

* superiority, "A beats B" (by more than a claimed minimum effect θ, 0 unless the claim names
  one; 0.5 for a probability of improvement): *reproduced* when the interval lies entirely
  above θ, *not reproduced* when it lies entirely at or below θ (it excludes the claimed
  effect), *inconclusive* otherwise;
* equivalence, "A performs as B" within ±m (two one-sided tests, each at 2.5%): *reproduced*
  when the interval lies inside (-m, m), *not reproduced* when it lies entirely outside
  [-m, m], *inconclusive* otherwise.

A row with fewer seeds than its statistic needs is inconclusive whatever its interval. For an
inconclusive row, ``seeds_needed`` is the fewest seeds n per setting at which the interval, at
the observed spread and effect, would be narrower than the distance from the effect to the
nearest boundary (θ, or ±m), so that it would decide either way.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import t as student_t

__all__ = ["BOOTSTRAP_MIN_SEEDS", "Effect", "MAX_SEEDS", "RULE", "Verdict", "bootstrap_effect",
           "equivalence", "seeds_needed", "superiority", "welch_difference"]

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
MAX_SEEDS = 10_000  # beyond this, seeds_needed says "more than MAX_SEEDS"
BOOTSTRAP_MIN_SEEDS = 3  # fewer seeds per task: a bootstrap interval is only their range

RULE = (
    "Verdicts, by one rule. Superiority (A beats B): *reproduced* when the 95% confidence "
    "interval of the effect A - B lies entirely above 0 (above the claimed minimum effect "
    "where a claim names one; above 0.5 for the probability of improvement P(A > B)); *not "
    "reproduced* when it lies entirely at or below it, i.e. the interval excludes the claimed"
    " effect; *inconclusive* otherwise. Equivalence (A performs as B within ±m points): "
    "*reproduced* when the interval lies inside (-m, m) (two one-sided tests, each at 2.5%); "
    "*not reproduced* when it lies entirely outside [-m, m]; *inconclusive* otherwise. Per "
    "task the effect is the difference of the mean final scores with a Welch t interval (at "
    "least 2 seeds per setting); over all tasks (2 or more), the IQM difference and P(A > B) "
    "with 95% stratified-bootstrap intervals (seeds of A and of B resampled within each task,"
    " 2000 resamples; at least 3 seeds per task and setting). A row with fewer seeds is "
    "inconclusive whatever its interval. Seeds that would decide an inconclusive row: the "
    "fewest n seeds per setting at which the interval, at the observed spread and effect, is "
    "narrower than the distance d from the effect to the nearest boundary (0, or ±m): per "
    "task the smallest n with t(0.975, Welch df at n) x sqrt((s_A² + s_B²) / n) < d (s: the "
    "seeds' sample standard deviations); over all tasks the smallest n with w x sqrt(n0 / n) "
    "< d (w: the bootstrap interval's half-width at the present n0 seeds). A row whose runs "
    "all scored the same, both sides and every seed (a ceiling or a floor), is marked "
    "*vacuous* whatever its verdict: those runs cannot tell A from B.")


@dataclass(frozen=True)
class Effect:
    point: float
    low: float
    high: float
    seeds: int  # seeds per setting now (the fewest of either side, over the tasks it pools)
    min_seeds: int  # fewer seeds than this: no verdict (the interval would understate spread)
    # the interval's half-width at n seeds per setting, at the observed spread; None when the
    # spread is unknown (a setting with a single seed)
    half_width: Callable[[int], float] | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class Verdict:
    outcome: str  # reproduced | not reproduced | inconclusive
    seeds_needed: int | None = None  # inconclusive: seeds per setting that would decide it
    more_seeds: int | None = None  # seeds_needed minus the seeds per setting now
    why: str = ""  # inconclusive: why, and what would decide it


def welch_difference(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> Effect:
    """mean(a) - mean(b) with a Welch t interval; infinite with fewer than 2 seeds a side."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    point = float(x.mean() - y.mean())
    seeds = min(x.size, y.size)
    if seeds < 2:
        return Effect(point, -math.inf, math.inf, seeds, 2)
    va, vb = float(x.var(ddof=1)), float(y.var(ddof=1))
    q = 1 - (1 - confidence) / 2

    def half_width(n: int) -> float:  # both settings at n seeds, the observed variances
        if va + vb == 0:
            return 0.0
        df = (n - 1) * (va + vb) ** 2 / (va**2 + vb**2)
        return float(student_t.ppf(q, df) * math.sqrt((va + vb) / n))

    se2 = va / x.size + vb / y.size
    if se2 == 0:
        return Effect(point, point, point, seeds, 2, half_width)
    df = se2**2 / ((va / x.size) ** 2 / (x.size - 1) + (vb / y.size) ** 2 / (y.size - 1))
    w = float(student_t.ppf(q, df) * math.sqrt(se2))
    return Effect(point, point - w, point + w, seeds, 2, half_width)


def bootstrap_effect(point: float, low: float, high: float, seeds: int,
                     min_seeds: int = BOOTSTRAP_MIN_SEEDS) -> Effect:
    """A bootstrap interval whose half-width shrinks as 1/sqrt(seeds); with a single seed per
    setting the bootstrap sees no spread, so none is assumed."""
    if seeds < 2:
        return Effect(point, low, high, seeds, min_seeds)
    w = (high - low) / 2
    return Effect(point, low, high, seeds, min_seeds, lambda n: w * math.sqrt(seeds / n))


def seeds_needed(effect: Effect, distance: float) -> int | None:
    """The fewest seeds per setting (at least one more than now, and at least the statistic's
    minimum) whose interval half-width is below ``distance``; None when no number does (an
    unknown spread, an effect on the boundary, or more than MAX_SEEDS)."""
    width = effect.half_width
    if width is None or not distance > 0:
        return None
    low = max(effect.seeds + 1, effect.min_seeds)
    if width(low) < distance:
        return low
    if width(MAX_SEEDS) >= distance:
        return None
    high = MAX_SEEDS  # width(low) >= distance > width(high); the width falls with n
    while high - low > 1:
        mid = (low + high) // 2
        low, high = (low, mid) if width(mid) < distance else (mid, high)
    return high


def superiority(effect: Effect, threshold: float = 0.0) -> Verdict:
    """A beats B by more than ``threshold`` (module docstring)."""
    if effect.seeds >= effect.min_seeds:
        if effect.low > threshold:
            return Verdict(REPRODUCED)
        if effect.high <= threshold:
            return Verdict(NOT_REPRODUCED)
    return _inconclusive(effect, abs(effect.point - threshold))


def equivalence(effect: Effect, margin: float) -> Verdict:
    """A is within ±``margin`` of B (module docstring)."""
    if effect.seeds >= effect.min_seeds:
        if -margin < effect.low and effect.high < margin:
            return Verdict(REPRODUCED)
        if effect.low > margin or effect.high < -margin:
            return Verdict(NOT_REPRODUCED)
    return _inconclusive(effect, abs(margin - abs(effect.point)))


def _inconclusive(effect: Effect, distance: float) -> Verdict:
    few = effect.seeds < effect.min_seeds
    needed = seeds_needed(effect, distance)
    if needed is not None:
        more = needed - effect.seeds
        return Verdict(INCONCLUSIVE, needed, more,
                       f"{'too few seeds; ' if few else ''}about {more} more seed"
                       f"{'s' if more != 1 else ''} per setting would decide it ({needed} in all)")
    if effect.half_width is None:
        why = (f"too few seeds: {effect.seeds} per setting; at least {effect.min_seeds} are "
               f"needed to measure the spread")
    elif not distance > 0:
        why = "the effect sits on the boundary: no number of seeds decides it at this spread"
    else:
        why = f"more than {MAX_SEEDS} seeds per setting would be needed at this spread"
    return Verdict(INCONCLUSIVE, why=why)
