"""A verdict on each of the paper's claims, from the runs: the rows of the report's Claims.

A claim with runs in several settings gets rows for each (``tracking.inference.contrasts``);
one without runs in any gets a "no runs" row. Each compared pair gets an aggregate row over 2
tasks or more (the mean of the task-level differences, on the scale of
``tracking.inference.scales``), then a row per task (per-task claims, or a pair with a single
task). A task whose runs all sit at a ceiling or floor tells nothing of the difference, so an
aggregate leaves it out (and says so) while 2 tasks or more remain. Each row names its method
(paired or not, and why not), whether its seeds shared one demonstration set, and its verdict
by ``tracking.inference.verdicts``; then Holm's adjustment over every row with a verdict gives
each its family-wise decision (``tracking.inference.multiplicity``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from tracking.inference.claims import Claim, load_claims, of_suite, same_value
from tracking.inference.contrasts import Contrast, claim_runs, contrasts, matches
from tracking.inference.effects import Effect, paired_difference, tasks_difference, welch_difference
from tracking.inference.multiplicity import holm
from tracking.inference.scales import scale_of
from tracking.inference.verdicts import (
    DECIDED,
    INCONCLUSIVE,
    NO_SPREAD,
    Verdict,
    equivalence,
    no_verdict,
    superiority,
)
from tracking.paper import table_cells
from tracking.results import RunResult
from tracking.tables import PAPER_NAMES

__all__ = ["ClaimRow", "Claims", "MEAN_OVER_TASKS", "PER_TASK", "build_claims"]

PER_TASK, MEAN_OVER_TASKS = "difference of means", "mean difference over tasks"
_SEEDS = re.compile(r"seeds [0-9/-]+( per task)?, ")  # what _seeds_text and the rows write


@dataclass(frozen=True)
class ClaimRow:
    claim: Claim
    comparison: str  # "PREFORL vs BC": the effect is A - B
    scope: str  # a task, or "N tasks" (aggregate)
    statistic: str  # difference of means | mean difference over tasks | "" (no runs)
    setting: str  # suite, obs, profile, seeds (A/B), episodes; or why there are no runs
    differs: tuple[str, ...]  # how the setting differs from the paper's
    threshold: float  # θ for superiority, the margin m for equivalence
    effect: Effect | None = None  # None: no runs
    verdict: Verdict | None = None
    paper_effect: float | None = None  # the paper's own A - B (its table's means)
    method: str = ""  # the interval's method, paired or not (and why not)
    data: str = ""  # one demonstration set for every seed, or one per seed
    unit: str = ""  # aggregate rows: what the pooled 0-100 means
    holm: str = ""  # the decision under Holm's adjustment over the report's rows
    suite: str = ""  # the runs' suite (the claim's, or a variant of it)
    tasks: tuple[str, ...] = ()  # the tasks the row pools (a task's row: that one)
    sides: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())  # the values of A and of B

    @property
    def outcome(self) -> str:
        return self.verdict.outcome if self.verdict else "no runs"

    @property
    def setting_without_seeds(self) -> str:
        """The setting as its contrast names it (``Setting.text("")``): the same for a row
        at every count of seeds, and in the caption of the row's claim figure."""
        return _SEEDS.sub("", self.setting)


@dataclass
class Claims:
    rows: list[ClaimRow]
    contrasts: list[Contrast]


def build_claims(results: Iterable[RunResult], claims: Sequence[Claim] | None = None, *,
                 confidence: float = 0.95) -> Claims:
    """Every claim's rows, in the claims' order, and the contrasts they came from; intervals at
    ``confidence`` (a sequential look's own level: ``tracking.inference.sequential``)."""
    results = list(results)
    out = Claims([], [])
    for claim in load_claims() if claims is None else claims:
        runs = claim_runs(claim, results)
        found = contrasts(claim, runs)
        out.contrasts += found
        for values_a, values_b in claim.pairs():
            mine = [c for c in found if (c.values_a, c.values_b) == (values_a, values_b)]
            for contrast in mine:
                out.rows += _rows(contrast, confidence)
            if not mine:
                out.rows.append(_no_runs(claim, runs, values_a, values_b))
    out.rows = _with_holm(out.rows)
    return out


def _with_holm(rows: list[ClaimRow]) -> list[ClaimRow]:
    """Each row with a verdict gets its decision under Holm's adjustment over all of them."""
    family = [i for i, row in enumerate(rows) if row.verdict and row.verdict.has_verdict]
    adjusted = holm([rows[i].verdict.p_value for i in family])  # type: ignore[union-attr]
    out = list(rows)
    for i, p in zip(family, adjusted, strict=True):
        outcome = rows[i].outcome
        out[i] = replace(rows[i], holm=outcome if outcome in DECIDED and p < 0.05
                         else INCONCLUSIVE)
    return out


def _rows(contrast: Contrast, confidence: float) -> list[ClaimRow]:
    """The aggregate row (with 2 tasks or more), then one per task (per-task claims, and any
    claim whose runs cover a single task)."""
    claim = contrast.claim
    a, b = contrast.scores(contrast.a), contrast.scores(contrast.b)
    tasks = list(a)
    scale = scale_of(contrast.setting.suite)
    comparison = f"{contrast.label_a} vs {contrast.label_b}"
    differs = contrast.setting.differs(claim)
    threshold = claim.margin if claim.kind == "equivalence" else claim.min_effect
    per_task = {task: _task_effect(contrast, task, confidence) for task in tasks}
    sides = (contrast.values_a, contrast.values_b)

    def blocked(scope_tasks: Sequence[str]) -> Verdict | None:
        return no_verdict([scale.normalize(t, side[t]) for t in scope_tasks for side in (a, b)],
                          scale.bounds)

    def judged(effect: Effect, scope_tasks: Sequence[str]) -> Verdict:
        judge = equivalence if claim.kind == "equivalence" else superiority
        return blocked(scope_tasks) or judge(effect, threshold)

    def data(scope_tasks: Sequence[str]) -> str:
        counts = {contrast.datasets(t) for t in scope_tasks}
        return ("one demonstration set shared by every seed (the spread is training and "
                "evaluation noise)" if counts == {1} else "a demonstration set per seed")

    rows = []
    if len(tasks) > 1:
        # a task at a ceiling or floor tells nothing of the difference: pooled without it
        free = [t for t in tasks if (v := blocked([t])) is None or v.outcome == NO_SPREAD]
        pool = free if len(free) > 1 else tasks
        effect = tasks_difference([per_task[t][0].scaled(scale.factors.get(t, 1.0))
                                   for t in pool], confidence)
        verdict = judged(effect, pool)
        paired = sum(contrast.pairing(t).paired for t in pool)
        left_out = (f"; {len(tasks) - len(pool)} at a ceiling or floor left out"
                    if len(pool) < len(tasks) else "")
        method = (f"{effect.method} ({len(pool)} tasks, {effect.df:g} df); {paired} of "
                  f"{len(pool)} paired by seed{left_out}" if verdict.has_verdict else "")
        rows.append(ClaimRow(claim, comparison, f"{len(tasks)} tasks", MEAN_OVER_TASKS,
                             contrast.setting.text(_seeds_text(a, b)), differs, threshold, effect,
                             verdict, method=method, data=data(tasks), unit=scale.unit,
                             suite=contrast.setting.suite, tasks=tuple(pool), sides=sides))
    if claim.per_task or len(tasks) == 1:
        for task in tasks:
            effect, method = per_task[task]
            verdict = judged(effect, [task])
            rows.append(ClaimRow(
                claim, comparison, task, PER_TASK,
                contrast.setting.text(f"seeds {len(a[task])}/{len(b[task])}"), differs,
                threshold, effect, verdict, _paper_effect(claim, contrast, task),
                method=method if verdict.has_verdict else "", data=data([task]),
                suite=contrast.setting.suite, tasks=(task,), sides=sides))
    return rows


def _task_effect(contrast: Contrast, task: str, confidence: float) -> tuple[Effect, str]:
    """The task's effect and its method: paired by seed where the design is, else Welch's."""
    pairing = contrast.pairing(task)
    if pairing.paired:
        effect = paired_difference(pairing.differences, confidence)
        if effect.se > 0:
            return effect, f"paired t ({effect.seeds} seeds, {effect.df:g} df)"
        why = "unpaired: every seed's difference the same, no paired spread"
    else:
        why = pairing.why_not
    a, b = (contrast.scores(side)[task] for side in (contrast.a, contrast.b))
    effect = welch_difference(a, b, confidence)
    return effect, f"Welch t ({why})"


def _seeds_text(a: dict[str, list[float]], b: dict[str, list[float]]) -> str:
    def span(side: dict[str, list[float]]) -> str:
        counts = {len(v) for v in side.values()}
        return f"{min(counts)}" if len(counts) == 1 else f"{min(counts)}-{max(counts)}"
    return f"seeds {span(a)}/{span(b)} per task"


def _paper_effect(claim: Claim, contrast: Contrast, task: str) -> float | None:
    """The paper's mean of A minus its mean of B on ``task``, from ``claim.table``."""
    if claim.table is None or not of_suite(contrast.setting.suite, claim.suite):
        return None
    cells = [c for c in table_cells(claim.table) if c.task == task]

    def mean(values: Sequence[str]) -> float | None:
        if "algo" in claim.names:  # the paper's algorithm columns (its own forms)
            names = {PAPER_NAMES.get(a, a) for v in values if (a := claim.parts(v)["algo"])}
            means = [c.mean for c in cells if c.method in names and not c.setting]
        else:
            means = [c.mean for c in cells if c.setting.partition("=")[0] == claim.param
                     and any(same_value(c.setting.partition("=")[2], v) for v in values)]
        return float(np.mean(means)) if means else None

    ours, theirs = mean(contrast.values_a), mean(contrast.values_b)
    return None if ours is None or theirs is None else ours - theirs


def _no_runs(claim: Claim, runs: list[RunResult], values_a: Sequence[str],
             values_b: Sequence[str]) -> ClaimRow:
    counts = [sum(matches(claim, r, v) for r in runs) for v in (values_a, values_b)]
    label_a, label_b = claim.label(values_a), claim.label(values_b)
    where = claim.suite if not claim.any_suite else "any suite"
    why = (f"no runs of both in one setting ({label_a}: {counts[0]} runs, {label_b}: "
           f"{counts[1]} runs, ablation {claim.ablation}, {where})")
    threshold = claim.margin if claim.kind == "equivalence" else claim.min_effect
    return ClaimRow(claim, f"{label_a} vs {label_b}", "—", "", why, (), threshold)
