"""Search spaces: the paper's ablation grids, expanded into one trial spec per run.

Every trial is crossed over tasks x algos x grid values x seeds, and named from those values
(``metaworld-door-open-preforl-sigma=0.02-seed1``; a Minari dataset id's ``/`` as ``.``: names are
folder names), never randomly, so that a resumed sweep and MLflow find the same trial again.
Every trial's config is built, and it and the task's data are validated (``Suite.check_run``),
here, before Ray starts anything.

A ``--grid`` or ``--set`` name that only some of the sweep's algos take (an algorithm's own
hyperparameter, ``Algorithm.Hyperparameters``) applies to those; the others run once a seed
and setting of the names they take, as the baseline of that grid. A name no algo takes is an
error.

Trials are listed (and so run) task by task, and within a task seed by seed, every grid value
and algo of a seed next to each other: a sweep stopped part-way leaves each compared setting of
its tasks with the same number of seeds, give or take one, rather than one algo's seeds all
done and the other's none.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

from preforl.config import TrainConfig, parse_value
from preforl.errors import ConfigError
from preforl.suites import Suite

__all__ = ["ABLATIONS", "DEFAULT_SEEDS", "GRIDS", "QUICK_TASKS", "TrialSpec", "ablation_grid",
           "expand_trials", "key_part", "parse_grids", "show_value"]

ABLATIONS = ("none", "sigma", "lambda", "k", "ratio")
_SIGMA_METAWORLD = (0.005, 0.01, 0.02, 0.03, 0.05, 0.08)  # Figure 4 left: 0.5% ... 8%
_SIGMA_OTHER = (0.005, 0.01, 0.02, 0.05)  # Figure 4 right (Adroit); used for the other suites
GRIDS: dict[str, dict[str, tuple[Any, ...]]] = {
    "sigma": {"sigma": _SIGMA_METAWORLD},
    "lambda": {"lam": (0.25, 0.5, 1.0)},  # Table 6
    "k": {"k": (20, 50, 100, 150), "window": (200,)},  # Table 7: window fixed at 200
    "ratio": {"ratio": (1, 5, 10, math.inf)},  # Table 5
}
# The README's default: a few quick MetaWorld tasks, both algorithms, fits 15 minutes on 2 cores.
QUICK_TASKS = {"metaworld": ("door-open", "button-press")}
DEFAULT_SEEDS = {"paper": 5, "quick": 2}


@dataclass(frozen=True)
class TrialSpec:
    key: str  # the trial's name: suite, task, algo, swept values, seed
    suite: str
    task: str
    algo: str
    seed: int
    profile: str
    ablation: str
    swept: dict[str, Any]  # the grid values of this trial (params that vary in the sweep)
    values: dict[str, Any]  # every hyperparameter override (swept ones included)
    # tags of the trial's run beyond the schema's: an added round's (``sweeps/rounds.py``)
    tags: dict[str, str] = field(default_factory=dict)

    def config(self, suite: Suite) -> TrainConfig:
        return suite.config(self.profile, **self.values)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def ablation_grid(suite: Suite, ablation: str) -> dict[str, tuple[Any, ...]]:
    if ablation not in ABLATIONS:
        raise ConfigError(f"unknown ablation {ablation!r}; valid: {', '.join(ABLATIONS)}")
    if ablation == "none":
        return {}
    if ablation == "sigma" and suite.name != "metaworld":
        return {"sigma": _SIGMA_OTHER}
    return dict(GRIDS[ablation])


def parse_grids(items: list[str]) -> dict[str, tuple[Any, ...]]:
    """``--grid name=v1,v2`` -> {name: (v1, v2)} with typed values (``hidden`` takes ``;``
    between settings, e.g. ``hidden=256,256;1024,1024``)."""
    grids: dict[str, tuple[Any, ...]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or not values:
            raise ConfigError(f"--grid expects name=v1,v2,..., got {item!r}")
        parts = values.split(";") if name == "hidden" else values.split(",")
        grids[name.strip()] = tuple(parse_value(name.strip(), v.strip()) for v in parts)
    return grids


def expand_trials(
    suite: Suite,
    *,
    tasks: list[str],
    algos: list[str],
    seeds: int,
    profile: str,
    ablation: str,
    overrides: dict[str, Any],
    grids: dict[str, tuple[Any, ...]],
    eval_episodes: int | None = None,
) -> list[TrialSpec]:
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    for task in tasks:
        suite.check_task(task)
    given = set(grids) | set(overrides)
    for name, option in (("algo", "--algos"), ("seed", "--seeds")):
        if name in given:
            raise ConfigError(f"{name} is set by {option}, not --set or --grid")
    grid = {**ablation_grid(suite, ablation), **grids}
    clash = sorted(set(grid) & set(overrides))
    if clash:
        raise ConfigError(f"{', '.join(clash)} is both swept and fixed with --set; drop one")
    fixed = dict(overrides)
    if eval_episodes is not None:
        fixed["eval_episodes"] = eval_episodes
    names = list(grid)
    varying = [n for n in names if len(grid[n]) > 1]
    takes = _names_taken(algos, [*names, *fixed])
    trials, keys = [], set()
    for task, seed, combo, algo in itertools.product(
        tasks, range(seeds), itertools.product(*(grid[n] for n in names)), algos
    ):
        swept = {n: v for n, v in zip(names, combo, strict=True) if n in takes[algo]}
        values = {**{n: v for n, v in fixed.items() if n in takes[algo]}, **swept,
                  "algo": algo, "seed": seed}
        shown = "-".join(f"{n}={show_value(swept[n])}" for n in varying if n in swept)
        key = "-".join(part for part in (suite.name, key_part(task), algo, shown, f"seed{seed}")
                       if part)
        if key in keys:  # an algo without some grid names: once for their values
            continue
        keys.add(key)
        spec = TrialSpec(key, suite.name, task, algo, seed, profile, ablation,
                         {n: swept[n] for n in varying if n in swept}, values)
        suite.check_run(task, spec.config(suite))  # every value and the data, before anything
        trials.append(spec)
    return trials


def _names_taken(algos: list[str], names: list[str]) -> dict[str, set[str]]:
    """For each algo, the ``names`` it is given: those it takes (TrainConfig's, its own
    hyperparameters), and those no algo of the sweep takes (so that its config refuses them,
    naming the valid ones)."""
    from preforl.algorithms import get_algorithm, hyperparameters
    from preforl.config import field_names

    own = {algo: {f.name for f in hyperparameters(get_algorithm(algo))} for algo in algos}
    shared = set(field_names())
    taken_by_some = {n for n in names if n in shared or any(n in mine for mine in own.values())}
    return {algo: {n for n in names if n in shared or n in own[algo] or n not in taken_by_some}
            for algo in algos}


def key_part(task: str) -> str:
    """``task`` as trial names show it: a Minari dataset id's ``/`` as ``.`` (a trial's name is
    its folder's in Ray's storage)."""
    return task.replace("/", ".")


def show_value(value: Any, float_format: str = "g") -> str:
    """A hyperparameter's value as trial names show it: hidden sizes as 256x256, inf as inf,
    other floats in ``float_format``."""
    if isinstance(value, tuple):
        return "x".join(str(v) for v in value)
    if isinstance(value, float):
        return "inf" if value == math.inf else format(value, float_format)
    return str(value)
