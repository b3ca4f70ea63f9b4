"""The paper's claims, kept as data in ``paper_claims.csv``, and a verdict on each from the runs.

One row per claim: ``id``; ``claim``, the paper's statement in short; ``where`` it is made
(table, figure, section); ``kind``, ``superiority`` (A beats B by more than ``min_effect``) or
``equivalence`` (each value of A is within ±``margin`` of B, the default setting); ``suite``,
where the paper makes it (its variants too: suites named ``SUITE-...``, such as
``metaworld-full-demos``), and ``any_suite`` 1 for a claim about the method, checked on every
suite that has the runs (a suite other than the paper's is flagged); the runs: ``ablation``
(their ablation tag) and ``param``, ``algo`` (A and B are algorithms) or a hyperparameter (A
and B are its values, space-separated, of PREFORL's runs; in a superiority claim A's values
are pooled into one group, and B's), or several joined by ``+`` (``algo+policy``: A
``preforl+fixed_var``, B ``bc+gaussian``, runs whose settings differ in both); ``per_task``
1 for a verdict per task besides the aggregate ones; ``table``, the paper's table whose
numbers give the paper's own effect per task; ``paper_obs``, ``paper_seeds``,
``paper_episodes``, the paper's setting (empty: unstated).

Runs are compared only within one setting: the same suite, profile and hyperparameters but the
compared one (seed, dataset and logging cadence aside). A claim with runs in several settings
gets rows for each; one without runs in any gets a "no runs" row. Each compared pair gets its
aggregate rows over 2 tasks or more (IQM difference; and P(A > B) for superiority), then a row
per task (per-task claims, or a pair with a single task). The statistics and the
verdict rule are ``tracking.stats`` and ``tracking.verdicts``.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from preforl.catalog import get_spec
from tracking.paper import table_cells
from tracking.results import NOT_SETTINGS, RunResult
from tracking.stats import iqm, probability_of_improvement_ci, stratified_bootstrap_ci
from tracking.tables import PAPER_NAMES
from tracking.verdicts import Effect, Verdict, bootstrap_effect, equivalence, superiority, welch_difference

__all__ = ["PAPER_CLAIMS", "Claim", "ClaimRow", "Claims", "Contrast", "Setting", "build_claims",
           "load_claims"]

PAPER_CLAIMS = Path(__file__).with_name("paper_claims.csv")
SYMBOLS = {"sigma": "σ", "lam": "λ"}


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    where: str
    kind: str  # superiority | equivalence
    suite: str
    any_suite: bool
    ablation: str
    param: str  # "algo" or a hyperparameter
    a: tuple[str, ...]
    b: tuple[str, ...]
    min_effect: float
    margin: float
    per_task: bool
    table: int | None
    paper_obs: str = ""
    paper_seeds: str = ""
    paper_episodes: str = ""

    def pairs(self) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
        """(A values, B values) compared: one pair, or one per value of A (equivalence)."""
        return [((v,), self.b) for v in self.a] if self.kind == "equivalence" else [(self.a, self.b)]

    @property
    def names(self) -> tuple[str, ...]:
        """The compared params: ``algo``, a hyperparameter, or several joined by ``+``
        (``algo+policy``: each value names them all, ``bc+gaussian``)."""
        return tuple(self.param.split("+"))

    def parts(self, value: str) -> dict[str, str]:
        """One side's value as {param: value} (``bc+gaussian`` -> algo bc, policy gaussian)."""
        return dict(zip(self.names, value.split("+"), strict=True))

    def label(self, values: Sequence[str]) -> str:
        if len(self.names) > 1:
            return " + ".join(_compound_label(self.parts(v)) for v in values)
        if self.param == "algo":
            return " + ".join(PAPER_NAMES.get(v, v) for v in values)
        name = SYMBOLS.get(self.param, self.param)
        shown = [_format(self.param, v) for v in values]
        return f"{name}={shown[0]}" if len(shown) == 1 else f"{name} ∈ {{{', '.join(shown)}}}"

    @property
    def paper_setting(self) -> str:
        parts = [self.suite, f"obs={self.paper_obs or 'unstated'}", "profile=paper",
                 f"{self.paper_seeds or 'unstated'} seeds",
                 f"{self.paper_episodes or 'unstated'} episodes"]
        return ", ".join(parts)


@cache
def load_claims(path: Path = PAPER_CLAIMS) -> tuple[Claim, ...]:
    with path.open(newline="") as file:
        return tuple(Claim(
            row["id"], row["claim"], row["where"], row["kind"], row["suite"],
            row["any_suite"] == "1", row["ablation"], row["param"], tuple(row["a"].split()),
            tuple(row["b"].split()), float(row["min_effect"] or 0), float(row["margin"] or 0),
            row["per_task"] == "1", int(row["table"]) if row["table"] else None,
            row["paper_obs"], row["paper_seeds"], row["paper_episodes"])
            for row in csv.DictReader(file))


@dataclass(frozen=True)
class Setting:
    suite: str
    obs: str
    profile: str
    episodes: str
    variant: str = ""  # what tells it from the claim's other settings ("" when it has one)

    def text(self, seeds: str) -> str:
        parts = [self.suite, f"obs={self.obs}", f"profile={self.profile}", seeds,
                 f"{self.episodes} episodes", self.variant]
        return ", ".join(p for p in parts if p)

    def differs(self, claim: Claim) -> tuple[str, ...]:
        """How this differs from the paper's setting for ``claim`` (empty: it is the paper's)."""
        out = []
        if self.suite != claim.suite:
            out.append(f"suite {self.suite} (paper: {claim.suite})")
        if claim.paper_obs and self.obs != claim.paper_obs:
            out.append(f"obs {self.obs} (paper: {claim.paper_obs})")
        if self.profile != "paper":
            out.append(f"profile {self.profile} (paper: paper)")
        if claim.paper_episodes and self.episodes != claim.paper_episodes:
            out.append(f"{self.episodes} episodes (paper: {claim.paper_episodes})")
        return tuple(out)


@dataclass
class Contrast:
    """Two groups of runs in one setting, over the tasks both have runs for."""
    claim: Claim
    values_a: tuple[str, ...]  # the algorithm or the hyperparameter's values of each side
    values_b: tuple[str, ...]
    setting: Setting
    a: dict[str, list[RunResult]]  # task -> runs, tasks in the suite's order
    b: dict[str, list[RunResult]]

    @property
    def label_a(self) -> str:
        return self.claim.label(self.values_a)

    @property
    def label_b(self) -> str:
        return self.claim.label(self.values_b)

    def scores(self, side: dict[str, list[RunResult]]) -> dict[str, list[float]]:
        return {task: [r.score for r in runs] for task, runs in side.items()}


@dataclass(frozen=True)
class ClaimRow:
    claim: Claim
    comparison: str  # "PREFORL vs BC": the effect is A - B
    scope: str  # a task, or "N tasks" (aggregate)
    statistic: str  # difference of means | IQM difference | P(A > B) | "" (no runs)
    setting: str  # suite, obs, profile, seeds (A/B), episodes; or why there are no runs
    differs: tuple[str, ...]  # how the setting differs from the paper's
    threshold: float  # θ for superiority (0.5 for P(A > B)), the margin m for equivalence
    effect: Effect | None = None  # None: no runs
    verdict: Verdict | None = None
    paper_effect: float | None = None  # the paper's own A - B (its table's means)
    # "every run of both sides scored 100": runs that cannot tell A from B (a ceiling or a
    # floor), so a verdict of equivalence, or of no difference, says nothing
    vacuous: str = ""

    @property
    def outcome(self) -> str:
        return self.verdict.outcome if self.verdict else "no runs"


@dataclass
class Claims:
    rows: list[ClaimRow]
    contrasts: list[Contrast]


def build_claims(results: Iterable[RunResult], claims: Sequence[Claim] | None = None, *,
                 reps: int = 2000, seed: int = 0) -> Claims:
    """Every claim's rows, in the claims' order, and the contrasts they came from."""
    results = list(results)
    out = Claims([], [])
    for claim in load_claims() if claims is None else claims:
        runs = _claim_runs(claim, results)
        contrasts = _contrasts(claim, runs)
        out.contrasts += contrasts
        for values_a, values_b in claim.pairs():
            mine = [c for c in contrasts if (c.values_a, c.values_b) == (values_a, values_b)]
            for contrast in mine:
                out.rows += _rows(contrast, reps, seed)
            if not mine:
                out.rows.append(_no_runs(claim, runs, values_a, values_b))
    return out


def _claim_runs(claim: Claim, results: list[RunResult]) -> list[RunResult]:
    runs = [r for r in results if r.ablation == claim.ablation
            and (claim.any_suite or _of_suite(r.suite, claim.suite))]
    if "algo" not in claim.names:
        runs = [r for r in runs if r.algo == "preforl"
                and all(name in r.params for name in claim.names)]
    return runs


def _contrasts(claim: Claim, runs: list[RunResult]) -> list[Contrast]:
    settings: dict[tuple, list[RunResult]] = defaultdict(list)
    for run in runs:
        settings[_setting_key(claim, run)].append(run)
    out = []
    for key in sorted(settings):
        suite, profile, params = key
        values = dict(params)
        varied = _varied([k for k in settings if k[:2] == key[:2]])
        setting = Setting(suite, values.get("obs", "unknown"), profile or "unknown",
                          values.get("eval_episodes", "unknown"),
                          ", ".join(f"{k}={values.get(k, '-')}" for k in varied))
        order = get_spec(suite).tasks
        for values_a, values_b in claim.pairs():
            a, b = (_by_task([r for r in settings[key] if _matches(claim, r, v)], order)
                    for v in (values_a, values_b))
            common = [t for t in a if t in b]
            if common:
                out.append(Contrast(claim, values_a, values_b, setting,
                                    {t: a[t] for t in common}, {t: b[t] for t in common}))
    return out


def _setting_key(claim: Claim, run: RunResult) -> tuple[str, str, tuple[tuple[str, str], ...]]:
    params = tuple(sorted((k, v) for k, v in run.params.items()
                          if k not in NOT_SETTINGS and k not in claim.names))
    return run.suite, run.profile, params


def _of_suite(suite: str, claimed: str) -> bool:
    """``suite`` is ``claimed`` or one of its variants (``metaworld-full-demos``)."""
    return suite == claimed or suite.startswith(f"{claimed}-")


def _varied(keys: list[tuple]) -> list[str]:
    """The params whose values differ between settings of one suite and profile."""
    names = sorted({k for _, _, params in keys for k, _ in params})
    return [n for n in names if len({dict(p).get(n) for _, _, p in keys}) > 1
            and n not in ("obs", "eval_episodes")]


def _by_task(runs: list[RunResult], order: Sequence[str]) -> dict[str, list[RunResult]]:
    grouped: dict[str, list[RunResult]] = defaultdict(list)
    for run in sorted(runs, key=lambda r: r.seed):
        grouped[run.task].append(run)
    return {t: grouped[t] for t in [*order, *sorted(set(grouped) - set(order))] if t in grouped}


def _matches(claim: Claim, run: RunResult, values: Sequence[str]) -> bool:
    def side(value: str) -> bool:
        for name, wanted in claim.parts(value).items():
            got = run.algo if name == "algo" else run.params.get(name)
            if got is None or not _same(got, wanted):
                return False
        return True

    return any(side(v) for v in values)


def _compound_label(parts: dict[str, str]) -> str:
    """``PREFORL (policy=fixed_var)``: the algorithm, then the other compared params."""
    algo = parts.get("algo")
    rest = ", ".join(f"{SYMBOLS.get(k, k)}={_format(k, v)}" for k, v in parts.items()
                     if k != "algo")
    return f"{PAPER_NAMES.get(algo, algo)} ({rest})" if algo else rest


def _same(x: str, y: str) -> bool:
    try:
        return float(x) == float(y)
    except ValueError:
        return x == y


def _format(param: str, value: str) -> str:
    try:
        number = float(value)
    except ValueError:
        return value
    if math.isinf(number):
        return "∞"
    return f"{100 * number:g}%" if param == "sigma" else f"{number:g}"


def _rows(contrast: Contrast, reps: int, seed: int) -> list[ClaimRow]:
    """The aggregate rows (with 2 tasks or more), then one per task (per-task claims, and
    any claim whose runs cover a single task)."""
    claim = contrast.claim
    a, b = contrast.scores(contrast.a), contrast.scores(contrast.b)
    tasks = list(a)
    comparison = f"{contrast.label_a} vs {contrast.label_b}"
    differs = contrast.setting.differs(claim)
    judge = _judge(claim)
    threshold = claim.margin if claim.kind == "equivalence" else claim.min_effect
    rows = []

    def vacuous(scope_tasks: Sequence[str]) -> str:
        values = {s for t in scope_tasks for side in (a, b) for s in side[t]}
        if len(values) != 1:
            return ""
        return (f"vacuous: every run of both sides scored {values.pop():g}, so these "
                f"runs cannot tell {contrast.label_a} from {contrast.label_b}")

    if len(tasks) > 1:
        seeds = min(len(v) for v in (*a.values(), *b.values()))
        scope, setting = f"{len(tasks)} tasks", contrast.setting.text(_seeds_text(a, b))
        columns = [np.asarray(side[t], dtype=float) for side in (a, b) for t in tasks]
        n = len(tasks)
        point, low, high = stratified_bootstrap_ci(
            columns, lambda cols: iqm(cols[:n]) - iqm(cols[n:]), reps, 0.95, seed)
        effect = bootstrap_effect(point, low, high, seeds)
        rows.append(ClaimRow(claim, comparison, scope, "IQM difference", setting, differs,
                             threshold, effect, judge(effect, threshold),
                             vacuous=vacuous(tasks)))
        if claim.kind == "superiority":
            point, low, high = probability_of_improvement_ci(a, b, reps, 0.95, seed)
            effect = bootstrap_effect(point, low, high, seeds)
            rows.append(ClaimRow(claim, comparison, scope, "P(A > B)", setting, differs, 0.5,
                                 effect, superiority(effect, 0.5), vacuous=vacuous(tasks)))
    if claim.per_task or len(tasks) == 1:
        for task in tasks:
            effect = welch_difference(a[task], b[task])
            rows.append(ClaimRow(
                claim, comparison, task, "difference of means",
                contrast.setting.text(f"seeds {len(a[task])}/{len(b[task])}"), differs,
                threshold, effect, judge(effect, threshold),
                _paper_effect(claim, contrast, task), vacuous([task])))
    return rows


def _judge(claim: Claim):
    return equivalence if claim.kind == "equivalence" else superiority


def _seeds_text(a: dict[str, list[float]], b: dict[str, list[float]]) -> str:
    def span(side: dict[str, list[float]]) -> str:
        counts = {len(v) for v in side.values()}
        return f"{min(counts)}" if len(counts) == 1 else f"{min(counts)}-{max(counts)}"
    return f"seeds {span(a)}/{span(b)} per task"


def _paper_effect(claim: Claim, contrast: Contrast, task: str) -> float | None:
    """The paper's mean of A minus its mean of B on ``task``, from ``claim.table``."""
    if claim.table is None or not _of_suite(contrast.setting.suite, claim.suite):
        return None
    cells = [c for c in table_cells(claim.table) if c.task == task]

    def mean(values: Sequence[str]) -> float | None:
        if "algo" in claim.names:  # the paper's algorithm columns (its own forms)
            names = {PAPER_NAMES.get(a, a) for v in values if (a := claim.parts(v)["algo"])}
            means = [c.mean for c in cells if c.method in names and not c.setting]
        else:
            means = [c.mean for c in cells if c.setting.partition("=")[0] == claim.param
                     and any(_same(c.setting.partition("=")[2], v) for v in values)]
        return float(np.mean(means)) if means else None

    ours, theirs = mean(contrast.values_a), mean(contrast.values_b)
    return None if ours is None or theirs is None else ours - theirs


def _no_runs(claim: Claim, runs: list[RunResult], values_a: Sequence[str],
             values_b: Sequence[str]) -> ClaimRow:
    counts = [sum(_matches(claim, r, v) for r in runs) for v in (values_a, values_b)]
    label_a, label_b = claim.label(values_a), claim.label(values_b)
    where = claim.suite if not claim.any_suite else "any suite"
    why = (f"no runs of both in one setting ({label_a}: {counts[0]} runs, {label_b}: "
           f"{counts[1]} runs, ablation {claim.ablation}, {where})")
    threshold = claim.margin if claim.kind == "equivalence" else claim.min_effect
    return ClaimRow(claim, f"{label_a} vs {label_b}", "—", "", why, (), threshold)
