"""Seeds added in rounds until a verdict is reached, by a rule that stays valid although the
data are looked at before each round (``sweeps/run.py --until-decided [--max-seeds N]``).

The plan: looks at n_1 (the sweep's ``--seeds``), n_1 + Δ, ..., N seeds a setting, with
Δ = ceil((N - n_1) / 3), so at most four looks. Alpha spending (Lan & DeMets, 1983) with a
Pocock-type function, α(t) = α ln(1 + (e - 1) t) at the information fraction t = n / N: look j
spends α_j = α(t_j) - α(t_{j-1}), and a row is decided at look j when its interval at
confidence 1 - α_j decides it by the rule of ``tracking.inference.verdicts``. By Bonferroni's
inequality the chance of any wrong decision over all the looks is at most Σ α_j = α = 5%,
whatever the correlation between looks: conservative, and valid for t intervals at a few seeds,
where the classical group-sequential boundaries (computed for normal statistics of known
variance) are not. The Pocock-type function spends much of α early (2.0% of the 5% at 3 of 10
seeds), so a clear effect stops at the first looks; the measured error rate and power are in
``tests/test_sequential.py``.

A row decided at a look keeps that verdict and asks for no more seeds; a row with no verdict
possible (ceiling, floor, no spread) asks for none; an open row asks for the next round's seeds
for the settings it compares.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from tracking.inference.claims import Claim
from tracking.inference.rows import ClaimRow, build_claims
from tracking.inference.verdicts import DECIDED
from tracking.results import RunResult

__all__ = ["ALPHA", "Look", "SequentialRow", "levels", "row_key", "schedule",
           "sequential_verdicts"]

ALPHA = 0.05
MAX_LOOKS = 4


def schedule(first: int, most: int) -> list[int]:
    """Seeds a setting at each look: ``first``, then steps of Δ up to ``most``."""
    if first < 2:
        raise ValueError(f"the first look needs at least 2 seeds a setting, got {first}")
    if most < first:
        raise ValueError(f"--max-seeds ({most}) must be at least --seeds ({first})")
    step = max(1, math.ceil((most - first) / (MAX_LOOKS - 1)))
    return [*range(first, most, step), most] if most > first else [first]


def _spent(fraction: float) -> float:
    return ALPHA * math.log(1 + (math.e - 1) * fraction)


def levels(looks: Sequence[int]) -> list[float]:
    """α_j of each look (module docstring); they sum to ``ALPHA``."""
    most = looks[-1]
    spent = [_spent(n / most) for n in looks]
    return [spent[0], *(b - a for a, b in zip(spent, spent[1:], strict=False))]


@dataclass(frozen=True)
class Look:
    number: int  # 1-based
    seeds: int  # seeds a setting at this look
    level: float  # α_j


@dataclass(frozen=True)
class SequentialRow:
    row: ClaimRow  # as it stood at ``look``
    look: Look  # where it was decided, or the last look it reached
    open: bool  # inconclusive with looks left: asks for the next round's seeds

    @property
    def decided(self) -> bool:
        return self.row.outcome in DECIDED


def row_key(row: ClaimRow) -> tuple[str, str, str, str]:
    """A row's identity across looks: claim, comparison, scope, setting (seeds aside)."""
    return row.claim.id, row.comparison, row.scope, row.setting_without_seeds


def sequential_verdicts(results: Iterable[RunResult], looks: Sequence[int],
                        claims: Sequence[Claim] | None = None) -> list[SequentialRow]:
    """Each row's sequential verdict from the runs so far: look j reads the runs of seeds
    below ``looks[j]``, at its level; a row reaches a look once it has that many seeds a
    setting, and a row decided at a look keeps its verdict."""
    results = list(results)
    out: dict[tuple[str, str, str, str], SequentialRow] = {}
    for number, (seeds, level) in enumerate(zip(looks, levels(looks), strict=True), start=1):
        runs = [r for r in results if r.seed < seeds]
        for row in build_claims(runs, claims, confidence=1 - level).rows:
            key = row_key(row)
            earlier = out.get(key)
            if row.verdict is None or (earlier is not None and not earlier.open):
                continue
            have = row.effect.seeds if row.effect is not None else 0
            if earlier is not None and have < seeds:  # this look's seeds are not all in yet
                continue
            asks = (row.verdict.has_verdict and row.outcome not in DECIDED
                    and number < len(looks))
            out[key] = SequentialRow(row, Look(number, have, level), asks)
    return list(out.values())
