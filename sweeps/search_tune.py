"""A search (``sweeps/search.py``'s ``SearchPlan``) on Ray Tune: the space as Tune domains,
the searcher, ASHA, the MLflow callback with one child run per member, and the closing table.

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

import argparse
import math
import os
import pickle
import shutil
import sys
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from ray import tune
from ray.tune.search import ConcurrencyLimiter, Searcher
from ray.tune.search.variant_generator import parse_spec_vars

from preforl.suites import get_suite
from sweeps.describe import write_report
from sweeps.grouped import OBJECTIVE, member_file
from sweeps.mlflow_callback import MlflowSweepCallback, error_text
from sweeps.search import SEARCH_ABLATION, Dist, GroupSpec, SearchPlan
from sweeps.space import TrialSpec
from tracking import schema
from tracking.mlflow_logger import MlflowLogger, find_or_create_run, git_commit

__all__ = ["DistinctSearch", "RandomSearch", "SchedulerState", "SearchMlflowCallback",
           "build_tuner", "domain", "format_search_table", "tune_search"]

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


def _trial_name(trial: Any) -> str:
    group = GroupSpec.from_dict(trial.config["group"])
    return group.key(group.params(trial.config))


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


class SearchMlflowCallback(MlflowSweepCallback):
    """``MlflowSweepCallback`` for search trials: one child run per member (task, seed) of a
    configuration, tagged ``config``; a configuration the scheduler stopped is FINISHED with
    the tags ``stopped_by`` and ``stopped_at_step``."""

    def __init__(self, *args: Any, max_t: int, scheduler_name: str, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.max_t = max_t
        self.scheduler_name = scheduler_name
        self._members: dict[str, MlflowLogger] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {**super().__getstate__(), "_members": {}}

    def member(self, trial: Any, spec: TrialSpec) -> MlflowLogger:
        if spec.key not in self._members:
            group = GroupSpec.from_dict(trial.config["group"])
            parent = self.parent
            tags = schema.trial_tags(suite=spec.suite, task=spec.task, algo=spec.algo,
                                     ablation=spec.ablation, seed=spec.seed, profile=spec.profile,
                                     swept=spec.swept, git_commit=git_commit())
            tags[schema.CONFIG] = group.key(group.params(trial.config))
            run = find_or_create_run(
                parent.client, self._experiment_id, key_tag=schema.TRIAL_KEY, key=spec.key,
                run_name=spec.key, parent_run_id=parent.run_id, tags=tags)
            config = spec.config(get_suite(spec.suite))
            run.log_params(config.to_params())
            run.log_config({"spec": spec.as_dict(), "config": config.to_params(),
                            "configuration": tags[schema.CONFIG]})
            self._members[spec.key] = run
        return self._members[spec.key]

    @staticmethod
    def members_of(trial: Any) -> list[TrialSpec]:
        group = GroupSpec.from_dict(trial.config["group"])
        return group.members(group.params(trial.config))

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        step = (trial.last_result or {}).get("step")
        self._outbox.put(partial(self._log_group_completion, trial, trial.checkpoint, step))

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._outbox.put(partial(self._log_group_error, trial, error_text(trial)))

    def _log_result(self, trial: Any, result: dict, timestamp: int) -> None:
        members = result.get("members", {})
        for spec in self.members_of(trial):
            payload = members.get(spec.key)
            if payload is None:
                continue
            run = self.member(trial, spec)
            run.log_history(payload.get("history", []), timestamp)
            if "dataset_digest" in payload:
                run.log_params({schema.DATASET_ID: payload["dataset_id"]})
                run.log_dataset(payload["dataset_id"], payload["dataset_digest"],
                                payload["dataset_id"])
            run.set_tags({k: v for k, v in {**result, **payload}.items() if k in schema.RUN_INFO})

    def _log_group_completion(self, trial: Any, checkpoint: tune.Checkpoint | None,
                              step: int | None) -> None:
        with tempfile.TemporaryDirectory() as folder:
            saved = checkpoint.to_directory(f"{folder}/all") if checkpoint is not None else None
            for index, spec in enumerate(self.members_of(trial)):
                run = self.member(trial, spec)
                source = Path(saved, member_file(index)) if saved else None
                if source is not None and source.exists():
                    single = Path(folder, f"member{index}")
                    single.mkdir()
                    shutil.copyfile(source, single / "checkpoint.pt")
                    run.log_artifact(single, schema.ARTIFACT_CHECKPOINT)
                if step is not None and step < self.max_t:
                    run.set_tags({schema.STOPPED_BY: self.scheduler_name,
                                  schema.STOPPED_AT: int(step)})
                run.finish("FINISHED")

    def _log_group_error(self, trial: Any, error: str) -> None:
        for spec in self.members_of(trial):
            run = self.member(trial, spec)
            run.set_tags({schema.ERROR: error})
            run.finish("FAILED")


def build_tuner(args: argparse.Namespace, plan: SearchPlan, experiment: str, storage: Path,
                runnable: Any, callback: SearchMlflowCallback) -> tune.Tuner:
    space = {"group": plan.group.as_dict(), "cpus": args.cpus_per_trial,
             "eval_workers": args.eval_workers,
             **{name: domain(dist) for name, dist in plan.space.items()}}
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback

    sched = scheduler(plan)
    # Tune's CSV and JSON loggers, not TensorBoard's (it warns on every report about the
    # non-scalar ``members``), as sweeps/run.py does for grids
    callbacks: list[tune.Callback] = [callback, CSVLoggerCallback(), JsonLoggerCallback()]
    if sched is not None:
        callbacks.append(SchedulerState(sched))
    reporter = tune.CLIReporter(metric_columns={"step": "step", OBJECTIVE: OBJECTIVE},
                                parameter_columns={n: n for n in plan.space})
    return tune.Tuner(
        runnable, param_space=space,
        tune_config=tune.TuneConfig(
            metric=OBJECTIVE, mode="max", search_alg=searcher(plan), scheduler=sched,
            num_samples=plan.num_samples, trial_name_creator=_trial_name,
            trial_dirname_creator=_trial_name),
        run_config=tune.RunConfig(
            name=experiment, storage_path=str(storage), callbacks=callbacks,
            progress_reporter=reporter,
            failure_config=tune.FailureConfig(max_failures=args.max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=2)))


def tune_search(args: argparse.Namespace, plan: Any, storage: Path, report_dir: Path,
                tracking_uri: str, trainable: Any = None) -> int:
    """``sweeps/run.py``'s ``_tune`` for a search: ``plan`` is its SweepPlan."""
    import ray

    from sweeps.executor import trial_resources
    from sweeps.grouped import train_group

    search: SearchPlan = plan.search
    resources = trial_resources(args.cpus_per_trial, args.gpus_per_trial, args.eval_workers)
    needed, available = resources.required_resources, ray.cluster_resources()
    if any(available.get(k, 0) < v for k, v in needed.items()):
        from preforl.errors import PreforlError

        raise PreforlError(f"one trial needs {needed} but the cluster has {available}; lower "
                           f"--cpus-per-trial/--eval-workers/--gpus-per-trial or add nodes")
    group = search.group
    if search.note and not args.resume:
        print(f"note: {search.note}", flush=True)
    callback = SearchMlflowCallback(
        tracking_uri, plan.experiment, plan.experiment, {
            "suite": group.suite, "ablation": SEARCH_ABLATION, "profile": group.profile,
            "algos": group.algo, "tasks": ",".join(group.tasks), "storage": str(storage),
            "search": search.search, "space": search.space_text,
            "num_samples": search.num_samples, "seeds": group.seeds,
            "objective": group.statistic, "search_seed": search.seed,
            "scheduler": search.scheduler,
            **({"grace_period": search.grace_period,
                "reduction_factor": search.reduction_factor}
               if search.scheduler != "none" else {}),
            "max_concurrent": search.max_concurrent or "cluster"},
        max_t=search.max_t, scheduler_name=search.scheduler)
    runnable = tune.with_resources(trainable or train_group, resources)
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # the classic trial table, with chosen columns
    os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] = "1"  # the loggers are build_tuner's
    if args.resume:
        tuner = tune.Tuner.restore(str(storage / plan.experiment), runnable,
                                   resume_unfinished=True, resume_errored=True)
    else:
        tuner = build_tuner(args, search, plan.experiment, storage, runnable, callback)
    started = time.time()
    results = tuner.fit()
    rows = []
    # ignore: ResultGrid has no __iter__; it iterates through __getitem__, which mypy ignores
    for result in results:  # type: ignore[attr-defined]
        if result.config is None or "group" not in result.config:
            continue
        rows.append((result.config, result.metrics or {}, result.error))
    print(format_search_table(group, rows, search.max_t))
    failed = [(GroupSpec.from_dict(c["group"]).key(group.params(c)), e) for c, _, e in rows
              if e is not None]
    for key, error in failed:
        print(f"FAILED {key}: {str(error).strip().splitlines()[-1]}", file=sys.stderr)
    print(f"\n{len(rows)} configurations in {(time.time() - started) / 60:.1f} min; MLflow: "
          f"experiment {plan.experiment!r} at {tracking_uri} (one run per configuration, task "
          f"and seed, tag config)\n  mlflow ui --backend-store-uri {tracking_uri}\nRay "
          f"results: {storage / plan.experiment}")
    write_report(tracking_uri, [plan.experiment], report_dir)
    return 1 if failed else 0


def format_search_table(group: GroupSpec, rows: list[tuple[dict, dict, Any]], max_t: int
                        ) -> str:
    """Markdown: one row per configuration, best objective first; stopped and failed ones
    are marked, never ranked as if they had run to the end."""
    lines = [f"| configuration | {' | '.join(group.searched)} | {group.statistic} score over "
             f"{group.seeds * len(group.tasks)} runs | steps | status |",
             "|---|" + "---|" * (len(group.searched) + 3)]

    def rank(row: tuple[dict, dict, Any]) -> tuple[int, float]:
        _, metrics, error = row
        score = metrics.get(OBJECTIVE)
        complete = error is None and metrics.get("step", 0) >= max_t
        return (0 if complete else 1 if error is None else 2,
                -(score if isinstance(score, int | float) and not math.isnan(score) else -1e18))

    for config, metrics, error in sorted(rows, key=rank):
        params = group.params(config)
        typed = group.typed(params)
        step = metrics.get("step")
        score = metrics.get(OBJECTIVE)
        status = ("FAILED" if error is not None else "finished" if step is not None and
                  step >= max_t else f"stopped at step {step}" if step is not None else "not run")
        values = " | ".join(_cell(typed[n]) for n in group.searched)
        cell = f"{score:.2f}" if isinstance(score, int | float) else "—"
        lines.append(f"| {group.key(params)} | {values} | {cell} | {step or 0}/{max_t} | "
                     f"{status} |")
    return "\n".join(lines)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)
