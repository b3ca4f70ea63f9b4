"""The runs a claim compares: two groups of runs in one setting, task by task, and whether
they are paired by seed.

Runs are compared only within one setting: the same suite, profile and hyperparameters but the
compared one (seed, dataset and logging cadence aside). A task's two groups are *paired* when
they ran the same seeds (each seed as many runs a side as every other), and each seed's runs
of both sides came from one sweep and trained on one dataset: such runs start from the same
weights and draw the same batches, so their differences cancel the seed's luck. Otherwise the
task is compared unpaired, and says why.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from preforl.catalog import get_spec
from tracking import schema
from tracking.inference.claims import Claim, of_suite, same_value
from tracking.results import NOT_SETTINGS, RunResult

__all__ = ["Contrast", "Pairing", "Setting", "claim_runs", "contrasts", "matches"]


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

    def pairing(self, task: str) -> Pairing:
        """Whether ``task``'s two groups are paired by seed (the module docstring)."""
        return pairing(self.a[task], self.b[task])

    def datasets(self, task: str) -> int:
        """How many demonstration sets ``task``'s runs trained on (1: every seed shared one)."""
        return len({r.params.get(schema.DATASET_ID) for r in [*self.a[task], *self.b[task]]})


@dataclass(frozen=True)
class Pairing:
    differences: tuple[float, ...]  # per seed: mean of A's runs - mean of B's runs; () unpaired
    why_not: str = ""  # unpaired: why

    @property
    def paired(self) -> bool:
        return bool(self.differences)


def pairing(a: list[RunResult], b: list[RunResult]) -> Pairing:
    by_seed: dict[int, tuple[list[RunResult], list[RunResult]]] = defaultdict(lambda: ([], []))
    for side, runs in enumerate((a, b)):
        for run in runs:
            by_seed[run.seed][side].append(run)
    groups = by_seed.values()
    if any(not ours or not theirs for ours, theirs in groups):
        return Pairing((), "unpaired: the two sides ran different seeds")
    if len({(len(ours), len(theirs)) for ours, theirs in groups}) > 1:
        return Pairing((), "unpaired: the seeds have different numbers of runs")
    for ours, theirs in groups:
        if len({r.sweep for r in [*ours, *theirs]}) > 1:
            return Pairing((), "unpaired: a seed's runs come from different sweeps")
        if len({r.params.get(schema.DATASET_ID) for r in [*ours, *theirs]}) > 1:
            return Pairing((), "unpaired: a seed's runs trained on different datasets")
    return Pairing(tuple(float(np.mean([r.score for r in ours]) - np.mean([r.score for r in theirs]))
                         for _, (ours, theirs) in sorted(by_seed.items())))


def claim_runs(claim: Claim, results: list[RunResult]) -> list[RunResult]:
    runs = [r for r in results if r.ablation == claim.ablation
            and (claim.any_suite or of_suite(r.suite, claim.suite))]
    if "algo" not in claim.names:
        runs = [r for r in runs if r.algo == "preforl"
                and all(name in r.params for name in claim.names)]
    return runs


def contrasts(claim: Claim, runs: list[RunResult]) -> list[Contrast]:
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
            a, b = (_by_task([r for r in settings[key] if matches(claim, r, v)], order)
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


def matches(claim: Claim, run: RunResult, values: Sequence[str]) -> bool:
    def side(value: str) -> bool:
        for name, wanted in claim.parts(value).items():
            got = run.algo if name == "algo" else run.params.get(name)
            if got is None or not same_value(got, wanted):
                return False
        return True

    return any(side(v) for v in values)
