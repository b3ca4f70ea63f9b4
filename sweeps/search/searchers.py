"""The searchers and scheduler of a search (``sweeps/search/plan.py``'s ``SearchPlan``) on Ray Tune.

Searchers: ``random`` draws each configuration independently (``RandomSearch``: the n-th
draw depends only on ``--search-seed`` and n, so a resumed search draws what a straight one
would); ``optuna`` is Optuna's TPE (``ray.tune.search.optuna.OptunaSearch``, seeded). Both are
wrapped in ``DistinctSearch`` (a configuration already suggested, or one that is not a valid
config, e.g. window < k, is not run: the inner searcher is told and asked again) and, with
``--max-concurrent``, in Tune's ``ConcurrencyLimiter``. The paper's setting is the first point
(``points_to_evaluate``). Tune saves the searchers' state with the experiment and
``Tuner.restore`` reloads it; ASHA's rungs are saved through ``SchedulerState``, a callback,
since Tune saves a scheduler only with the experiment's first snapshot.
"""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
from ray import tune
from ray.tune.search import ConcurrencyLimiter, Searcher
from ray.tune.search.variant_generator import parse_spec_vars

from preforl.suites import get_suite
from sweeps.search.plan import GroupSpec, SearchPlan
from sweeps.search.space import Dist

__all__ = ["DistinctSearch", "RandomSearch", "SchedulerState", "domain", "scheduler",
           "searcher"]

_REDRAWS = 50  # suggestions DistinctSearch asks for before it calls the space exhausted


def domain(dist: Dist) -> Any:
    """The Tune domain of one searched hyperparameter (choices as their text)."""
    if dist.kind == "uniform":
        return tune.uniform(dist.low, dist.high)
    if dist.kind == "loguniform":
        return tune.loguniform(dist.low, dist.high)
    if dist.kind == "int":
        return tune.randint(int(dist.low), int(dist.high) + 1)  # upper bound excluded
    return tune.choice(list(dist.choices))


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


class RandomSearch(Searcher):
    """The points to evaluate first, then independent draws from the space's Tune domains:
    draw n uses ``numpy.random.default_rng([seed, n])``, nothing else."""

    def __init__(self, seed: int = 0, points_to_evaluate: list[dict[str, Any]] | None = None
                 ) -> None:
        super().__init__()
        self.seed = seed
        self.points = [dict(p) for p in points_to_evaluate or []]
        self.suggested = 0
        self.domains: dict[str, Any] = {}

    def set_search_properties(self, metric: str | None, mode: str | None, config: dict,
                              **spec: Any) -> bool:
        if metric:
            self._metric = metric
        if mode:
            self._mode = mode
        _, domains, grids = parse_spec_vars(config)
        if grids:
            raise ValueError("RandomSearch samples domains, not grid_search axes")
        self.domains = {"/".join(path): d for path, d in domains}
        return True

    def suggest(self, trial_id: str) -> dict[str, Any] | None:
        n = self.suggested
        self.suggested += 1
        if n < len(self.points):
            return dict(self.points[n])
        rng = np.random.default_rng([self.seed, n])
        return {name: _plain(d.sample(random_state=rng)) for name, d in self.domains.items()}

    def on_trial_complete(self, trial_id: str, result: dict | None = None,
                          error: bool = False) -> None:
        pass  # independent draws learn nothing

    def save(self, checkpoint_path: str) -> None:
        with open(checkpoint_path, "wb") as file:
            pickle.dump(self.__dict__, file)

    def restore(self, checkpoint_path: str) -> None:
        with open(checkpoint_path, "rb") as file:
            self.__dict__.update(pickle.load(file))


class _Check:
    """Picklable: why a suggested configuration is not a valid config (None when it is)."""

    def __init__(self, group: GroupSpec) -> None:
        self.group = group

    def __call__(self, params: dict[str, Any]) -> str | None:
        return self.group.check(get_suite(self.group.suite), params)


class DistinctSearch(Searcher):
    """Wraps a searcher so that no configuration is suggested twice and none that is invalid
    is suggested at all: such a suggestion is completed at once in the inner searcher (with
    the earlier result where there is one, else as an error) and it is asked again, up to
    ``_REDRAWS`` times; after that the space is taken as exhausted and the search ends.
    Tune saves this wrapper's state (``get_state``) beside the inner searcher's."""

    def __init__(self, searcher: Searcher, group: GroupSpec) -> None:
        super().__init__()
        self.searcher = searcher
        self.group = group
        self.check = _Check(group)
        self.keys: dict[str, str] = {}  # our trial id -> the configuration's name
        self.inner: dict[str, str] = {}  # our trial id -> the inner searcher's trial id
        self.results: dict[str, float | None] = {}  # configuration -> its last objective
        self.rejected: list[tuple[str, str]] = []  # (configuration, why) not run

    def set_search_properties(self, metric: str | None, mode: str | None, config: dict,
                              **spec: Any) -> bool:
        if metric:
            self._metric = metric
        if mode:
            self._mode = mode
        return self.searcher.set_search_properties(metric, mode, config, **spec)

    def suggest(self, trial_id: str) -> Any:  # a config, None (not now) or Searcher.FINISHED
        for attempt in range(_REDRAWS):
            inner_id = trial_id if attempt == 0 else f"{trial_id}-redraw{attempt}"
            config = self.searcher.suggest(inner_id)
            if config is None or config == Searcher.FINISHED:
                return config
            params = self.group.params(config)
            key = self.group.key(params)
            problem = None if key in self.results else self.check(params)
            if key not in self.results and problem is None:
                self.keys[trial_id], self.inner[trial_id] = key, inner_id
                self.results[key] = None
                return config
            earlier = self.results.get(key)
            self.rejected.append((key, problem or "suggested before"))
            if earlier is not None:
                self.searcher.on_trial_complete(inner_id, result={self.metric: earlier})
            else:
                self.searcher.on_trial_complete(inner_id, error=True)
        return Searcher.FINISHED

    def on_trial_result(self, trial_id: str, result: dict) -> None:
        if trial_id in self.inner:
            self.searcher.on_trial_result(self.inner[trial_id], result)

    def on_trial_complete(self, trial_id: str, result: dict | None = None,
                          error: bool = False) -> None:
        if trial_id not in self.inner:
            return
        if result and self.metric in result:
            self.results[self.keys[trial_id]] = float(result[self.metric])
        self.searcher.on_trial_complete(self.inner[trial_id], result=result, error=error)

    def get_state(self) -> dict[str, Any]:
        return {"keys": dict(self.keys), "inner": dict(self.inner),
                "results": dict(self.results), "rejected": list(self.rejected),
                "_metric": self._metric, "_mode": self._mode}

    def set_state(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def save(self, checkpoint_path: str) -> None:
        self.searcher.save(checkpoint_path)

    def restore(self, checkpoint_path: str) -> None:
        self.searcher.restore(checkpoint_path)


class SchedulerState(tune.Callback):
    """Saves the scheduler's state (ASHA's rungs) with the experiment's periodic snapshots, so
    a resumed search stops configurations against the rungs it had, not empty ones. It holds
    the very scheduler object the Tuner holds (both travel in one pickle)."""

    def __init__(self, scheduler: Any) -> None:
        self.scheduler = scheduler

    def get_state(self) -> dict[str, Any] | None:
        return {"scheduler": pickle.dumps(self.scheduler.__dict__)}

    def set_state(self, state: dict[str, Any]) -> None:
        self.scheduler.__dict__.update(pickle.loads(state["scheduler"]))


def searcher(plan: SearchPlan) -> Searcher:
    points = [plan.first_point] if plan.first_point else None
    if plan.search == "optuna":
        from ray.tune.search.optuna import OptunaSearch

        inner: Searcher = OptunaSearch(points_to_evaluate=points, seed=plan.seed)
    else:
        inner = RandomSearch(seed=plan.seed, points_to_evaluate=points)
    distinct = DistinctSearch(inner, plan.group)
    return ConcurrencyLimiter(distinct, plan.max_concurrent) if plan.max_concurrent else distinct


def scheduler(plan: SearchPlan) -> Any:
    if plan.scheduler == "asha":
        return tune.schedulers.ASHAScheduler(time_attr="step", max_t=plan.max_t,
                                             grace_period=plan.grace_period,
                                             reduction_factor=plan.reduction_factor)
    return None
