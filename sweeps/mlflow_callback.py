"""Logs a sweep to MLflow from the Tune driver: one parent run, one child run per trial.

Only the driver writes, so a sqlite store never sees concurrent writers and workers need no
access to the tracking server. Runs are found again by tag after a driver restart
(``--resume``), so each trial ends with exactly one child run.
"""

from __future__ import annotations

import tempfile
from typing import Any

from ray import tune

from preforl.suites import get_suite
from sweeps.space import TrialSpec
from tracking.mlflow_logger import (
    MlflowLogger,
    experiment_id,
    find_or_create_run,
    git_commit,
    make_client,
)

_INFO_KEYS = ("dataset_id", "node_id", "device", "gpu_ids")


class MlflowSweepCallback(tune.Callback):
    def __init__(self, tracking_uri: str, experiment: str, sweep: str,
                 sweep_params: dict[str, Any]) -> None:
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.sweep = sweep
        self.sweep_params = sweep_params
        self._runs: dict[str, MlflowLogger] = {}
        self._parent: MlflowLogger | None = None

    def __getstate__(self) -> dict[str, Any]:  # Tune pickles callbacks with the experiment
        return {**self.__dict__, "_runs": {}, "_parent": None}

    @property
    def parent(self) -> MlflowLogger:
        if self._parent is None:
            client = make_client(self.tracking_uri)
            self._experiment_id = experiment_id(client, self.experiment)
            self._parent = find_or_create_run(
                client, self._experiment_id, key_tag="sweep", key=self.sweep,
                run_name=self.sweep, tags={"git_commit": git_commit(), **{
                    k: v for k, v in self.sweep_params.items() if k in ("suite", "ablation")}})
            self._parent.log_params(self.sweep_params)
        return self._parent

    def child(self, trial: tune.experiment.Trial) -> MlflowLogger:
        if trial.trial_id not in self._runs:
            spec = TrialSpec(**trial.config["spec"])
            parent = self.parent
            run = find_or_create_run(
                parent.client, self._experiment_id, key_tag="trial_key", key=spec.key,
                run_name=spec.key, parent_run_id=parent.run_id,
                tags={"suite": spec.suite, "task": spec.task, "algo": spec.algo,
                      "ablation": spec.ablation, "seed": spec.seed, "profile": spec.profile,
                      "git_commit": git_commit(), "swept": ",".join(spec.swept)})
            config = spec.config(get_suite(spec.suite))
            run.log_params(config.to_params())
            run.log_config({"spec": spec.as_dict(), "config": config.to_params()})
            self._runs[trial.trial_id] = run
        return self._runs[trial.trial_id]

    def setup(self, **info: Any) -> None:
        self.parent  # noqa: B018  (fail before the first trial if tracking is unusable)

    def on_trial_result(self, iteration: int, trials: list, trial, result: dict, **info) -> None:
        run = self.child(trial)
        for point in result.get("history", []):
            point = dict(point)
            step = point.pop("step")
            run.log_metrics(point, step)
        if "dataset_digest" in result:
            run.log_params({"dataset_id": result["dataset_id"]})
            run.log_dataset(result["dataset_id"], result["dataset_digest"], result["dataset_id"])
        run.set_tags({k: result[k] for k in _INFO_KEYS if k in result})

    def on_trial_complete(self, iteration: int, trials: list, trial, **info) -> None:
        run = self.child(trial)
        if trial.checkpoint is not None:
            with tempfile.TemporaryDirectory() as folder:
                run.log_artifact(trial.checkpoint.to_directory(folder), "checkpoint")
        run.finish("FINISHED")

    def on_trial_error(self, iteration: int, trials: list, trial, **info) -> None:
        run = self.child(trial)
        run.set_tags({"error": _error_text(trial)})
        run.finish("FAILED")

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        self.parent.finish("FINISHED")


def _error_text(trial) -> str:
    error = getattr(trial, "error_file", None)
    if error:
        try:
            with open(error) as file:
                return file.read()[-4000:]
        except OSError:
            pass
    return "trial failed"
