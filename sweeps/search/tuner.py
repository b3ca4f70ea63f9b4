"""A search (``sweeps/search/plan.py``'s ``SearchPlan``) on Ray Tune: the space as Tune domains,
the searcher and scheduler (``sweeps/search/searchers.py``), the MLflow callback with one child run per
member, and the closing table.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Any

from ray import tune

from preforl.suites import get_suite
from sweeps.describe import write_report
from sweeps.mlflow_callback import MlflowSweepCallback, error_text
from sweeps.outcome import sweep_exit_code
from sweeps.search.grouped import OBJECTIVE, member_file
from sweeps.search.plan import SEARCH_ABLATION, GroupSpec, SearchPlan
from sweeps.search.searchers import SchedulerState, domain, scheduler, searcher
from sweeps.space import TrialSpec
from sweeps.tune_state import fit_through_memory_kills
from tracking import schema
from tracking.mlflow_logger import MlflowLogger, find_or_create_run, git_commit

__all__ = ["SearchMlflowCallback", "build_tuner", "format_search_table", "tune_search"]

def _trial_name(trial: Any) -> str:
    group = GroupSpec.from_dict(trial.config["group"])
    return group.key(group.params(trial.config))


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

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        """Nothing: a configuration's member runs are made at its first report (``member``),
        not as a grid's trial run is (a search trial is no one run)."""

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
            trial_dirname_creator=_trial_name, reuse_actors=True),  # as sweeps/run.py's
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
    from sweeps.search.grouped import train_group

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
    def restored_tuner() -> tune.Tuner:
        with callback.restoring():  # the restored callbacks log where this command says
            return tune.Tuner.restore(str(storage / plan.experiment), runnable,
                                      resume_unfinished=True, resume_errored=True)

    tuner = (restored_tuner() if args.resume
             else build_tuner(args, search, plan.experiment, storage, runnable, callback))
    started = time.time()
    results, _ = fit_through_memory_kills(tuner, restored_tuner, storage / plan.experiment,
                                          args.max_failures)
    rows = []
    for result in results:  # a ResultGrid iterates through __getitem__
        if result.config is None or "group" not in result.config:
            continue
        rows.append((result.config, result.metrics or {}, result.error))
    print(format_search_table(group, rows, search.max_t))
    print(f"\n{len(rows)} configurations in {(time.time() - started) / 60:.1f} min; MLflow: "
          f"experiment {plan.experiment!r} at {tracking_uri} (one run per configuration, task "
          f"and seed, tag config)\n  mlflow ui --backend-store-uri {tracking_uri}\nRay "
          f"results: {storage / plan.experiment}")
    write_report(tracking_uri, [plan.experiment], report_dir)
    return sweep_exit_code(storage / plan.experiment,
                           [(group.key(group.params(c)), e) for c, _, e in rows if e is not None])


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
