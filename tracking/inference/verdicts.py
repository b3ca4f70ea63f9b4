"""The verdict rule: what a claim's measured effect and its 95% interval decide.

``RULE`` states it in words (the report prints it, with the coverage the rule was measured to
have: ``tracking.inference.calibration``). In short:

* no verdict where the data cannot decide: every run of both sides within 2 points of the
  score's bound (a ceiling or a floor: ``SuiteSpec.score_bounds``), or no spread at all;
* superiority, "A beats B" (by more than a claimed θ, 0 unless the claim names one):
  *reproduced* when the interval lies above θ, *not reproduced* when it lies at or below θ,
  *inconclusive* otherwise;
* equivalence, "A performs as B" within ±m (two one-sided tests, each at 2.5%): *reproduced*
  when the interval lies inside (-m, m), *not reproduced* when it lies outside [-m, m];
* an inconclusive row gets the seeds per setting that would decide it with 80% power
  (``tracking.inference.power``).

Each verdict carries the p-value of the test that makes (or would make) its decision, two-sided
at 5%, for the Holm adjustment of ``tracking.inference.multiplicity``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tracking.inference.effects import Effect
from tracking.inference.power import MAX_SEEDS, POWER, seeds_for_power

__all__ = ["BOUND_MARGIN", "DECIDED", "INCONCLUSIVE", "NOT_REPRODUCED", "NO_SPREAD", "NO_VERDICTS",
           "REPRODUCED", "RULE", "Verdict", "equivalence", "no_verdict", "superiority"]

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
CEILING, FLOOR, NO_SPREAD = ("no verdict (ceiling)", "no verdict (floor)",
                             "no verdict (no spread)")
DECIDED = (REPRODUCED, NOT_REPRODUCED)
NO_VERDICTS = (CEILING, FLOOR, NO_SPREAD)
BOUND_MARGIN = 2.0  # points of the score's 0-100 scale

RULE = (
    "Verdicts, by one rule. *No verdict* where the runs cannot decide: every run of both "
    f"sides within {BOUND_MARGIN:g} points of the score's bound (a ceiling or a floor), or "
    "every run of each side the same score; a mean over tasks leaves out the tasks at a "
    "ceiling or floor while 2 or more remain. Otherwise superiority (A beats B): *reproduced* "
    "when the 95% interval of A - B lies above 0 (above the claimed minimum effect where a "
    "claim names one), *not reproduced* when it lies at or below it, *inconclusive* "
    "otherwise; equivalence (A performs as B within ±m): *reproduced* when the interval lies "
    "inside (-m, m), *not reproduced* when it lies outside [-m, m], *inconclusive* otherwise. "
    "The interval, per task: where both settings ran the same seeds on the same data (a "
    "seed's runs start from the same weights and draw the same batches), a paired t interval "
    "over the seeds' differences (n - 1 df); otherwise Welch's t. Over tasks: the mean of the "
    "task-level differences with a t interval over the tasks (T - 1 df), so a claim about a "
    "suite is a claim about its typical task. Each row names its method. Seeds that would "
    f"decide an inconclusive row: the fewest per setting at which its interval would exclude "
    f"the boundary nearest its effect with {POWER:.0%} power (two-sided 5%), at the observed "
    "effect and spread (the paired spread where paired; over tasks, only the seeds' share of "
    "the error shrinks). Holm's adjustment over all the report's rows with a verdict is shown "
    "beside each row's own decision.")


@dataclass(frozen=True)
class Verdict:
    outcome: str  # reproduced | not reproduced | inconclusive | no verdict (...)
    p_value: float = 1.0  # two-sided, of the test that decides (or would decide) it
    seeds_needed: int | None = None  # inconclusive: seeds per setting at 80% power
    more_seeds: int | None = None  # seeds_needed minus the seeds per setting now
    why: str = ""  # no verdict or inconclusive: why, and what would decide it

    @property
    def has_verdict(self) -> bool:
        return self.outcome not in NO_VERDICTS


def no_verdict(groups: Sequence[Sequence[float]],
               bounds: tuple[float | None, float | None]) -> Verdict | None:
    """``groups``: the scores of each side's runs on each task the row pools (on the 0-100
    scale the bounds are on); ``bounds`` the score's range. None when the runs can decide."""
    runs = np.concatenate([np.asarray(g, dtype=float) for g in groups])
    low, high = bounds
    if high is not None and np.all(runs >= high - BOUND_MARGIN):
        return Verdict(CEILING, why=f"every run of both sides within {BOUND_MARGIN:g} points of "
                                    f"the score's maximum {high:g}")
    if low is not None and np.all(runs <= low + BOUND_MARGIN):
        return Verdict(FLOOR, why=f"every run of both sides within {BOUND_MARGIN:g} points of "
                                  f"the score's minimum {low:g}")
    if all(np.ptp(np.asarray(g, dtype=float)) == 0 for g in groups):
        return Verdict(NO_SPREAD, why="every run of each side on each task scored the same: "
                                      "no spread to measure")
    return None


def superiority(effect: Effect, threshold: float = 0.0) -> Verdict:
    """A beats B by more than ``threshold`` (module docstring)."""
    p = 2 * min(effect.p_above(threshold), effect.p_below(threshold))
    if effect.df > 0:
        if effect.low > threshold:
            return Verdict(REPRODUCED, min(p, 1.0))
        if effect.high <= threshold:
            return Verdict(NOT_REPRODUCED, min(p, 1.0))
    return _inconclusive(effect, abs(effect.point - threshold), min(p, 1.0))


def equivalence(effect: Effect, margin: float) -> Verdict:
    """A is within ±``margin`` of B (module docstring)."""
    inside = 2 * max(effect.p_above(-margin), effect.p_below(margin))
    outside = 2 * min(effect.p_above(margin), effect.p_below(-margin))
    if effect.df > 0:
        if -margin < effect.low and effect.high < margin:
            return Verdict(REPRODUCED, min(inside, 1.0))
        if effect.low > margin or effect.high < -margin:
            return Verdict(NOT_REPRODUCED, min(outside, 1.0))
    return _inconclusive(effect, abs(margin - abs(effect.point)), min(inside, outside, 1.0))


def _inconclusive(effect: Effect, distance: float, p: float) -> Verdict:
    if not effect.df > 0:
        plural = "s" if effect.seeds != 1 else ""
        return Verdict(INCONCLUSIVE, p, why=f"too few seeds or tasks for an interval: "
                                            f"{effect.seeds} seed{plural} per setting")
    needed = seeds_for_power(effect, distance)
    if needed is not None:
        more = needed - effect.seeds
        return Verdict(INCONCLUSIVE, p, needed, more,
                       f"about {more} more seed{'s' if more != 1 else ''} per setting would "
                       f"decide it with {POWER:.0%} power ({needed} in all)")
    if not distance > 0:
        why = "the effect sits on the boundary: no number of seeds decides it at this spread"
    elif effect.error_at is None:
        why = "every task shows the same difference: more seeds cannot be sized from it"
    elif effect.method == "t over tasks":
        why = (f"the effect varies too much between tasks for {MAX_SEEDS} seeds to decide it "
               f"with {POWER:.0%} power: more tasks would")
    else:
        why = f"more than {MAX_SEEDS} seeds per setting would be needed at this spread"
    return Verdict(INCONCLUSIVE, p, why=why)
