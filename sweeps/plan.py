"""A sweep's plan, built and validated before Ray starts: ``plan_sweep`` turns the command line
(``sweeps/cli.py``'s parser) into a ``SweepPlan``: the suite, its tasks, and every trial's
config (a grid's expanded by ``sweeps/space.py``; a search's planned by
``sweeps/search/plan.py``). ``sweeps/run.py`` runs plans; ``sweeps/describe.py`` and
``sweeps/estimate.py`` describe and time them."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from preforl.algorithms import get_algorithm
from preforl.config import parse_assignments
from preforl.errors import ConfigError
from preforl.suites import Suite, get_suite
from sweeps.search.plan import check_grid_arguments, plan_search, planned_runs
from sweeps.space import DEFAULT_SEEDS, QUICK_TASKS, TrialSpec, expand_trials, parse_grids

__all__ = ["SweepPlan", "plan_sweep"]


@dataclass(frozen=True)
class SweepPlan:
    """A validated sweep: every trial's config has been built."""

    suite: Suite
    tasks: list[str]
    trials: list[TrialSpec]
    experiment: str
    search: Any = None  # --search random|optuna: its sweeps.search.SearchPlan (trials: planned)
    round: int = 0  # --until-decided: the round of added seeds these trials are (0: the sweep's)
    # --until-decided: every trial its rounds could add, to --max-seeds (the most it can take)
    most: tuple[TrialSpec, ...] = ()

    @property
    def state_name(self) -> str:
        """The Ray storage folder and MLflow parent run of these trials: a round's its own,
        its runs in the sweep's experiment."""
        return f"{self.experiment}-round{self.round}" if self.round else self.experiment


def plan_sweep(args: argparse.Namespace) -> SweepPlan:
    suite = get_suite(args.suite)
    tasks = (args.tasks.split(",") if args.tasks else
             list(QUICK_TASKS.get(suite.name, suite.listed_tasks()[:2])) if args.profile == "quick"
             else list(suite.listed_tasks()))  # minari has no list: it asks for --tasks
    algos = (args.algos or ("preforl,bc" if args.ablation == "none" else "preforl")).split(",")
    for algo in algos:  # a built-in, an entry point or MODULE:CLASS; a bad one fails here
        get_algorithm(algo)
    if args.search != "grid" and args.until_decided:
        raise ConfigError("--until-decided adds seeds to a grid's compared settings; a search "
                          "(--search) picks configurations instead: drop one of them")
    if args.search != "grid":  # a search of --space, each configuration over seeds: sweeps/search/plan.py
        search = plan_search(args, suite, tasks, algos, DEFAULT_SEEDS[args.profile]
                             if args.seeds is None else args.seeds)
        return SweepPlan(suite, tasks, planned_runs(search), args.experiment or
                         f"{suite.name}-{args.search}-{args.profile}", search)
    check_grid_arguments(args)
    if args.until_decided:
        from sweeps.rounds import looks_of

        looks_of(args)  # a bad --max-seeds fails here, before Ray
    trials = expand_trials(
        suite, tasks=tasks, algos=algos, seeds=DEFAULT_SEEDS[args.profile] if args.seeds is None
        else args.seeds, profile=args.profile, ablation=args.ablation,
        overrides=parse_assignments(args.set), grids=parse_grids(args.grid),
        eval_episodes=args.eval_episodes)
    experiment = args.experiment or f"{suite.name}-{args.ablation}-{args.profile}"
    most: tuple[TrialSpec, ...] = ()
    if args.until_decided:
        most = tuple(expand_trials(
            suite, tasks=tasks, algos=algos, seeds=args.max_seeds, profile=args.profile,
            ablation=args.ablation, overrides=parse_assignments(args.set),
            grids=parse_grids(args.grid), eval_episodes=args.eval_episodes))
    return SweepPlan(suite, tasks, trials, experiment, most=most)
