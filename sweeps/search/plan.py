"""Searches beyond grids, planned and validated before Ray starts.

``--search random|optuna`` with one ``--space NAME=DIST`` per searched hyperparameter (the
syntax: ``sweeps/search/space.py``). Values are typed and checked like ``--set``: both bounds,
the middle of a range and every choice must make a valid config, so a bad space fails here
with one line, not in a trial.

A search trial is one *configuration* (a point of the space), trained on every task and seed
of the sweep (``GroupSpec.members``: ``--tasks`` x ``--seeds`` runs) in turn inside the trial
(``sweeps/search/grouped.py``); the searcher and the scheduler see its score over them
(``tracking.objective``: the mean or IQM of the per-suite-normalised scores), reported at every
evaluation point. MLflow still gets one child run per (configuration, task, seed), tagged
``config`` with the configuration's name.

Names are derived from the sampled values, never random: a configuration is
``SUITE-ALGO-NAME=VALUE-...-DIGEST`` (values rounded to 3 significant digits for reading, and
the first 8 hex digits of a SHA-1 of the exact values, so two configurations never share a
name), a member run ``SUITE-TASK-ALGO-NAME=VALUE-...-DIGEST-seedN``.

This module imports no Ray: ``sweeps/search/tuner.py`` turns a ``SearchPlan`` into Tune's
search space, searcher and scheduler.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import itertools
import json
from dataclasses import dataclass, field
from typing import Any

from preforl.config import at_least, parse_assignments
from preforl.errors import ConfigError
from preforl.suites import Suite
from sweeps.search.space import Dist, coerce, parse_space
from sweeps.space import TrialSpec, key_part, show_value
from tracking.objective import STATISTICS

__all__ = ["SCHEDULERS", "SEARCHES", "SEARCH_ABLATION", "GroupSpec", "SearchPlan",
           "add_search_arguments", "check_grid_arguments", "planned_runs", "plan_search"]

SEARCHES = ("grid", "random", "optuna")
SCHEDULERS = ("none", "asha")
SEARCH_ABLATION = "search"  # the ablation tag of a search's runs: never in the paper's tables
DEFAULT_SAMPLES = 10
# What a trial's budget and schedule are: the same for every configuration, so not searched.
_SCHEDULE = ("steps", "eval_every", "eval_episodes", "log_every", "checkpoint_every")


@dataclass(frozen=True)
class GroupSpec:
    """What every configuration of a search shares: the runs it is judged on (tasks x seeds)
    and the fixed values. Travels in each Tune trial's config (``as_dict``)."""

    suite: str
    tasks: tuple[str, ...]
    algo: str
    profile: str
    seeds: int
    searched: tuple[str, ...]
    fixed: dict[str, Any] = field(default_factory=dict)
    statistic: str = "mean"

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "tasks": list(self.tasks), "searched": list(self.searched)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GroupSpec:
        return cls(**{**data, "tasks": tuple(data["tasks"]), "searched": tuple(data["searched"])})

    def params(self, config: dict[str, Any]) -> dict[str, Any]:
        """The searched values of a trial's config (the searcher's form)."""
        return {name: config[name] for name in self.searched}

    def typed(self, params: dict[str, Any]) -> dict[str, Any]:
        return {name: coerce(name, params[name]) for name in self.searched}

    def digest(self, params: dict[str, Any]) -> str:
        exact = {name: repr(value) for name, value in self.typed(params).items()}
        return hashlib.sha1(json.dumps(exact, sort_keys=True).encode()).hexdigest()[:8]

    def _shown(self, params: dict[str, Any]) -> str:
        typed = self.typed(params)
        return "-".join(f"{name}={show_value(typed[name], '.3g')}" for name in self.searched)

    def key(self, params: dict[str, Any]) -> str:
        """The configuration's name: its Tune trial and the MLflow ``config`` tag."""
        return f"{self.suite}-{self.algo}-{self._shown(params)}-{self.digest(params)}"

    def members(self, params: dict[str, Any]) -> list[TrialSpec]:
        """One run per task and seed, in the order the trial trains them."""
        typed = self.typed(params)
        shown, digest = self._shown(params), self.digest(params)
        return [TrialSpec(f"{self.suite}-{key_part(task)}-{self.algo}-{shown}-{digest}-seed{seed}",
                          self.suite, task, self.algo, seed, self.profile, SEARCH_ABLATION,
                          dict(typed), {**self.fixed, **typed, "algo": self.algo, "seed": seed})
                for task in self.tasks for seed in range(self.seeds)]

    def check(self, suite: Suite, params: dict[str, Any]) -> str | None:
        """None when the configuration is valid, else why not (e.g. window < k)."""
        try:
            suite.config(self.profile, **{**self.fixed, **self.typed(params), "algo": self.algo})
        except ConfigError as error:
            return str(error)
        return None


@dataclass(frozen=True)
class SearchPlan:
    search: str  # random | optuna
    space: dict[str, Dist]
    group: GroupSpec
    num_samples: int
    max_concurrent: int | None
    seed: int  # the searcher's seed: the same seed samples the same configurations
    scheduler: str  # none | asha
    grace_period: int  # ASHA: gradient steps before a configuration can be stopped
    reduction_factor: float
    max_t: int  # the configurations' gradient steps
    first_point: dict[str, Any] | None  # the paper's setting, evaluated first (if in the space)
    note: str = ""  # said at the start (e.g. why the paper's setting is not evaluated first)

    @property
    def space_text(self) -> str:
        return " ".join(dist.text for dist in self.space.values())


def add_search_arguments(p: argparse.ArgumentParser) -> None:
    """The search options of ``sweeps/run.py``."""
    g = p.add_argument_group("search (sweeps/search/plan.py)")
    g.add_argument("--search", choices=SEARCHES, default="grid",
                   help="grid: every --grid/--ablation combination (default); random or optuna "
                        "(Optuna's TPE): --num-samples configurations of the --space")
    g.add_argument("--space", action="extend", nargs="+", default=[], metavar="NAME=DIST",
                   help="a searched hyperparameter: uniform:LO:HI, loguniform:LO:HI, int:LO:HI "
                        "or choice:A,B,C")
    g.add_argument("--num-samples", type=at_least(1),
                   help=f"configurations a search evaluates (default {DEFAULT_SAMPLES}), the "
                        f"paper's setting first")
    g.add_argument("--max-concurrent", type=at_least(1),
                   help="configurations trained at a time (default: as many as the CPUs hold)")
    g.add_argument("--search-seed", type=at_least(0), default=0,
                   help="the searcher's seed: the same seed samples the same configurations")
    g.add_argument("--objective", choices=STATISTICS, default="mean",
                   help="a configuration's score over its tasks and seeds: mean or iqm")
    g.add_argument("--scheduler", choices=SCHEDULERS, default="none",
                   help="asha: stop bad configurations early (ASHA) at evaluation points")
    g.add_argument("--grace-period", type=at_least(1),
                   help="ASHA: gradient steps before a configuration can be stopped "
                        "(default: eval_every)")
    g.add_argument("--reduction-factor", type=at_least(1.01, float), default=2.0,
                   help="ASHA: 1/F of the configurations go on at each rung (default 2)")


def check_grid_arguments(args: argparse.Namespace) -> None:
    """A grid sweep refuses the options only a search uses."""
    given = [option for option, value in (
        ("--space", args.space), ("--num-samples", args.num_samples),
        ("--max-concurrent", args.max_concurrent),
        ("--scheduler", args.scheduler != "none" and args.scheduler),
        ("--grace-period", args.grace_period), ("--objective", args.objective != "mean"))
        if value]
    if given:
        raise ConfigError(f"{', '.join(given)} take effect with --search random or optuna; a "
                          f"grid sweep (--search grid) runs each --grid combination once per "
                          f"seed")


def _check_probes(suite: Suite, profile: str, fixed: dict[str, Any], dist: Dist,
                  others: list[Dist]) -> None:
    """Each probe of ``dist`` (bounds, middle, choices) must make a valid config with some
    probes of the other searched hyperparameters (coupled ones, like k and window, may each
    be valid on their own); the first error found is the message."""
    combos = list(itertools.islice(itertools.product(*(o.probes() for o in others)), 4096))
    for value in dist.probes():
        first: ConfigError | None = None
        for combo in combos:
            values = {o.name: v for o, v in zip(others, combo, strict=True)}
            try:
                suite.config(profile, **{**fixed, **values, dist.name: value})
                break
            except ConfigError as error:
                first = first or error
        else:
            raise ConfigError(f"--space {dist.text}: {first}")


def plan_search(args: argparse.Namespace, suite: Suite, tasks: list[str], algos: list[str],
                seeds: int) -> SearchPlan:
    """Validates a search's options; raises ConfigError with one line on the first problem."""
    what = f"--search {args.search}"
    algos = algos if args.algos else ["preforl"]  # a search's default: PREFORL's space
    if len(algos) != 1:
        raise ConfigError(f"{what} searches one algorithm's hyperparameters; pass one with "
                          f"--algos (got {','.join(algos)})")
    if args.ablation != "none":
        raise ConfigError(f"{what}: --ablation {args.ablation} is a grid; drop it and search "
                          f"the hyperparameter with --space (e.g. --space sigma=loguniform:"
                          f"0.005:0.08)")
    if args.grid:
        raise ConfigError(f"{what}: --grid is for grid sweeps; search a list of values with "
                          f"--space NAME=choice:A,B")
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    for task in tasks:
        suite.check_task(task)
    space = parse_space(args.space)
    if not space:
        raise ConfigError(f"{what} needs the space to search: one --space NAME=DIST or more, "
                          f"e.g. --space sigma=loguniform:0.005:0.08")
    fixed: dict[str, Any] = dict(parse_assignments(args.set))
    if args.eval_episodes is not None:
        fixed["eval_episodes"] = args.eval_episodes
    for name in ("algo", "seed"):
        if name in fixed:
            raise ConfigError(f"{name} is set by {'--algos' if name == 'algo' else '--seeds'}, "
                              f"not --set or --grid")
    for name in ("algo", "seed"):
        if name in space:
            raise ConfigError(f"--space {name}: {name} is set by "
                              f"{'--algos' if name == 'algo' else '--seeds'}, not searched")
    for name in space:
        if name in _SCHEDULE:
            raise ConfigError(f"--space {name}: {name} is a trial's budget or schedule, the same "
                              f"for every configuration; fix it with --set {name}=VALUE")
        if name in fixed:
            raise ConfigError(f"{name} is both searched (--space) and fixed with --set; drop one")
    algo = algos[0]
    base = suite.config(args.profile, **fixed, algo=algo)  # a bad --set fails here
    for task in tasks:  # and data the fixed values cannot train on (minari: D+, env)
        suite.check_run(task, base)
    fixed = {name: getattr(base, name) for name in fixed}  # typed
    for dist in space.values():
        _check_probes(suite, args.profile, {**fixed, "algo": algo}, dist,
                      [d for d in space.values() if d is not dist])
    if not base.eval_episodes:
        raise ConfigError(f"{what} judges configurations by their evaluation score: "
                          f"eval_episodes must be > 0")
    grace = args.grace_period or base.eval_every or base.steps
    if args.scheduler == "asha":
        if not base.eval_every or base.eval_every >= base.steps:
            raise ConfigError(f"--scheduler asha stops configurations at evaluation points: "
                              f"set eval_every (now {base.eval_every}) between 1 and steps - 1 "
                              f"(steps={base.steps}), e.g. --set eval_every={max(1, base.steps // 4)}")
        if grace > base.steps:
            raise ConfigError(f"--grace-period {grace} is beyond the configurations' "
                              f"{base.steps} steps")
    elif args.grace_period:
        raise ConfigError("--grace-period is ASHA's: pass --scheduler asha")
    if args.search == "optuna" and importlib.util.find_spec("optuna") is None:
        raise ConfigError("--search optuna needs Optuna: pip install optuna (or pip install -e "
                          "'.[search]')")
    group = GroupSpec(suite.name, tuple(tasks), algo, args.profile, seeds, tuple(space), fixed,
                      args.objective)
    paper = {name: dist.point(getattr(base, name)) for name, dist in space.items()}
    outside = [f"{name}={show_value(getattr(base, name), '.3g')}" for name, v in paper.items()
               if v is None]
    note = (f"the paper's setting ({', '.join(outside)}) is outside the space, so it is not "
            f"evaluated first" if outside else "")
    return SearchPlan(
        search=args.search, space=space, group=group,
        num_samples=args.num_samples or DEFAULT_SAMPLES, max_concurrent=args.max_concurrent,
        seed=args.search_seed, scheduler=args.scheduler, grace_period=grace,
        reduction_factor=args.reduction_factor, max_t=base.steps,
        first_point=None if outside else paper, note=note)


def planned_runs(plan: SearchPlan) -> list[TrialSpec]:
    """The runs a search will make, for ``--dry-run`` and campaign counts: ``num_samples``
    configurations x tasks x seeds, the ones the searcher samples at run time named
    ``SUITE-TASK-ALGO-searchN-seedS`` (their size is the first configuration's)."""
    group = plan.group
    first = plan.first_point or {name: dist.probes()[0] for name, dist in plan.space.items()}
    members = group.members(first)
    runs = list(members) if plan.first_point else []
    for n in range(1 if plan.first_point else 0, plan.num_samples):
        runs += [TrialSpec(f"{group.suite}-{key_part(spec.task)}-{group.algo}-search{n}-"
                           f"seed{spec.seed}",
                           *list(spec.as_dict().values())[1:]) for spec in members]
    return runs
