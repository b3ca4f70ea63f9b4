"""Seeds that would decide an open row, at 80% power.

A row's 95% interval decides it once it excludes the boundary nearest its effect (θ, or ±m).
If the true effect were the one observed and the spread the one observed, the interval at n
seeds per setting excludes a boundary at distance d with probability

    power(n) = P(|T'| > t(0.975, df(n))),  T' ~ noncentral t(df(n), d / se(n)),

the power of the two-sided 5% test of "effect = boundary" (its far tail is counted too, as
textbooks do). ``seeds_for_power`` is the fewest n with power(n) >= 0.8: for a paired t that
is the textbook paired-sample size (34 pairs for d / s_d = 0.5), for Welch's t with equal
variances the two-sample size (64 per group for d / s = 0.5). Over tasks, more seeds shrink
only the seeds' share of the error; where the effect's spread over tasks alone keeps the power
under 0.8, no number of seeds decides the row (more tasks would).
"""

from __future__ import annotations

import math

from scipy.stats import nct
from scipy.stats import t as student_t

from tracking.inference.effects import Effect

__all__ = ["MAX_SEEDS", "POWER", "power", "seeds_for_power"]

POWER = 0.8
MAX_SEEDS = 10_000  # beyond this, "more than MAX_SEEDS"


def power(distance: float, se: float, df: float, confidence: float = 0.95) -> float:
    """The probability that a t interval (``se``, ``df``) excludes a value ``distance`` away
    from the true effect."""
    if se == 0:
        return 1.0 if distance > 0 else 0.0
    critical = student_t.ppf(1 - (1 - confidence) / 2, df)
    shift = abs(distance) / se
    near, far = nct.sf(critical, df, shift), nct.cdf(-critical, df, shift)
    # scipy's noncentral t gives nan for a far tail below ~1e-100 at large df
    return float(near + (0.0 if math.isnan(far) else far))


def seeds_for_power(effect: Effect, distance: float, target: float = POWER) -> int | None:
    """The fewest seeds per setting (more than now, at least 2) at which the row's interval
    excludes the boundary ``distance`` away with probability ``target``; None where no number
    up to MAX_SEEDS does, or the spread is unknown."""
    error_at = effect.error_at
    if error_at is None or not distance > 0:
        return None

    def enough(n: int) -> bool:
        se, df = error_at(n)
        return power(distance, se, df, effect.confidence) >= target

    low = max(effect.seeds + 1, 2)
    if enough(low):
        return low
    if not enough(MAX_SEEDS):
        return None
    high = MAX_SEEDS  # not enough(low), enough(high); power grows with n
    while high - low > 1:
        mid = (low + high) // 2
        low, high = (low, mid) if enough(mid) else (mid, high)
    return high
