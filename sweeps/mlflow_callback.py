"""Logs a sweep to MLflow from the Tune driver: one parent run, one child run per trial.

Only the driver writes, so a sqlite store never sees concurrent writers and workers need no
access to the tracking server. Runs are found again by tag after a driver restart
(``--resume``), so each trial ends with exactly one child run, and each metric with one point
per step (``MlflowLogger.log_history``: a trial resumed after a killed driver reports again the
steps since Tune last saved its state, which the run already holds). A trial's run starts when
Tune starts the trial and ends when Tune sees it end (the times taken then, not when a queued
write is sent), so its Duration in the MLflow UI is the trial's.

Tune resumes a sweep with the callback it pickled when the sweep started; unpickled inside
``restoring`` it takes the resuming driver's settings (tracking URI, report folder, archive),
so ``--resume`` logs where its own command line says. A resumed sweep ends with
``reconcile``: the driver's queue of writes lives in its memory, so a driver killed during an
outage loses what it held, and Tune does not report again what it had recorded before the
kill; every report is also in the trial's ``result.json`` in Ray's storage, which
``reconcile`` logs where the run lacks it.

A tracking-server outage does not fail trials: every write goes through an ``Outbox`` that
queues it while the server does not answer and sends it, in order, once the server is back.
The sweep's end waits up to ``outage_timeout`` seconds for the queue to empty, then fails with
a message (the trials' results are still in Ray's storage).
"""

from __future__ import annotations

import contextlib
import json
import logging
import tempfile
import time
from collections.abc import Iterable, Iterator
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, cast

from ray import tune

from preforl.suites import get_suite
from sweeps.space import TrialSpec
from tracking import schema
from tracking.mlflow_logger import (
    MlflowLogger,
    experiment_id,
    find_or_create_run,
    git_commit,
    make_client,
)
from tracking.outbox import Outbox

__all__ = ["MlflowSweepCallback", "error_text"]

if TYPE_CHECKING:
    from ray.tune.stopper import Stopper


# Attributes a sweep's pickled callback may lack (added after it was saved), with their defaults.
log = logging.getLogger(__name__)
CALLBACK_DEFAULTS: dict[str, Any] = {"description": "", "outage_timeout": 600.0, "archive": None}
# What the driver now restoring a sweep says about where to log (``restoring``), by sweep name
_RESTORING: dict[str, dict[str, Any]] = {}
_SETTINGS = ("tracking_uri", "experiment", "sweep_params", "description", "archive",
             "outage_timeout")


class MlflowSweepCallback(tune.Callback):
    def __init__(self, tracking_uri: str, experiment: str, sweep: str,
                 sweep_params: dict[str, Any], outage_timeout: float = 600.0,
                 description: str = "", archive: Path | None = None) -> None:
        """``description``: the parent run's, shown on its page in the MLflow UI (markdown).
        ``archive``: a campaign's archive folder (``tracking.archive``), where the sweep's runs
        are written again each time a trial ends, so a lost machine loses no finished trial."""
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.sweep = sweep
        self.sweep_params = sweep_params
        self.description = description
        self.archive = archive
        self.outage_timeout = outage_timeout
        self._runs: dict[str, MlflowLogger] = {}
        self._parent: MlflowLogger | None = None
        self._outbox = Outbox(tracking_uri)

    def __getstate__(self) -> dict[str, Any]:  # Tune pickles callbacks with the experiment
        return {**self.__dict__, "_runs": {}, "_parent": None, "_outbox": None}  # rebuilt

    def __setstate__(self, state: dict[str, Any]) -> None:
        """``--resume`` unpickles the callback Tune saved when the sweep started, possibly by an
        older version of this class: attributes added since take their defaults. Unpickled
        while a driver is ``restoring`` the sweep, it takes that driver's settings."""
        self.__dict__.update({**CALLBACK_DEFAULTS, **state,
                              **_RESTORING.get(state.get("sweep", ""), {})})
        self._outbox = Outbox(self.tracking_uri)

    @contextlib.contextmanager
    def restoring(self) -> Iterator[None]:
        """Around ``Tuner.restore``: Tune restores a sweep with the callbacks it pickled when
        the sweep started (``Tuner.restore`` takes no new ones), which would log a resumed
        sweep to the tracking URI, archive and report folder of its first driver. Callbacks
        of this sweep unpickled meanwhile take this one's settings instead: ``--resume
        --tracking-uri NEW`` logs to NEW."""
        _RESTORING[self.sweep] = {name: getattr(self, name) for name in _SETTINGS}
        try:
            yield
        finally:
            _RESTORING.pop(self.sweep, None)

    @property
    def parent(self) -> MlflowLogger:
        if self._parent is None:
            client = make_client(self.tracking_uri)
            self._experiment_id = experiment_id(client, self.experiment)
            self._parent = find_or_create_run(
                client, self._experiment_id, key_tag=schema.SWEEP, key=self.sweep,
                run_name=self.sweep, tags={schema.GIT_COMMIT: git_commit(), **{
                    k: v for k, v in self.sweep_params.items() if k in ("suite", "ablation")}})
            self._parent.log_params(self.sweep_params)
            if self.description:  # also on a run found again: where the report goes now
                self._parent.set_tags({schema.DESCRIPTION: self.description})
        return self._parent

    def child(self, trial: tune.experiment.Trial, reopen: bool = True,
              start_time: int | None = None) -> MlflowLogger:
        """The trial's run, found again (set back to RUNNING unless not ``reopen``) or made,
        started at ``start_time`` (ms; default now)."""
        if trial.trial_id not in self._runs:
            spec = TrialSpec(**trial.config["spec"])
            parent = self.parent
            run = find_or_create_run(
                parent.client, self._experiment_id, key_tag=schema.TRIAL_KEY, key=spec.key,
                run_name=spec.key, parent_run_id=parent.run_id, reopen=reopen,
                start_time=start_time,
                tags={**schema.trial_tags(suite=spec.suite, task=spec.task, algo=spec.algo,
                                          ablation=spec.ablation, seed=spec.seed,
                                          profile=spec.profile, swept=spec.swept,
                                          git_commit=git_commit()), **spec.tags})
            config = spec.config(get_suite(spec.suite))
            run.log_params(config.to_params())
            run.log_config({"spec": spec.as_dict(), "config": config.to_params()})
            self._runs[trial.trial_id] = run
        return self._runs[trial.trial_id]

    def setup(self, stop: Stopper | None = None, num_samples: int | None = None,
              total_num_samples: int | None = None, **info: Any) -> None:
        self.parent  # noqa: B018  (fail before the first trial if tracking is unusable)

    def on_trial_start(self, iteration: int, trials: list, trial, **info) -> None:
        self._outbox.put(partial(self._open_child, trial, True, _now_ms()))

    def on_trial_result(self, iteration: int, trials: list, trial, result: dict, **info) -> None:
        self._outbox.put(partial(self._log_result, trial, result, _now_ms()))

    def on_trial_complete(self, iteration: int, trials: list, trial, **info) -> None:
        self._outbox.put(partial(self._log_completion, trial, trial.checkpoint, _now_ms()))
        if self.archive is not None:
            self._outbox.put(self._archive_progress)

    def on_trial_error(self, iteration: int, trials: list, trial, **info) -> None:
        self._outbox.put(partial(self._log_error, trial, error_text(trial), _now_ms()))

    def on_step_end(self, iteration: int, trials: list, **info: Any) -> None:
        self._outbox.flush()  # retries writes queued during an outage

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        self._outbox.put(lambda: self.parent.finish("FINISHED"))
        self._outbox.drain(self.outage_timeout)

    def _open_child(self, trial: tune.experiment.Trial, reopen: bool,
                    start_time: int | None) -> None:
        self.child(trial, reopen, start_time)

    def reconcile(self, results: Iterable[Any]) -> None:
        """Completes the MLflow record of a resumed sweep from Ray's storage: for each trial
        (``ray.tune.Result``) every report of its ``result.json`` (points a run holds are
        skipped: ``MlflowLogger.log_history``), and its end if its run does not show it yet
        (FINISHED with its last checkpoint, or FAILED). Waits for an outage like the end of
        the sweep."""
        for result in results:
            rows = stored_reports(Path(result.path) / "result.json")
            if not rows or (result.config or rows[-1].get("config")) is None:
                continue
            trial = SimpleNamespace(
                trial_id=rows[-1]["trial_id"], config=result.config or rows[-1]["config"],
                checkpoint=result.checkpoint, last_result=result.metrics or rows[-1],
                error_file=Path(result.path) / "error.txt")
            # its status as it was (the namespace has the Trial attributes child() reads), a
            # run made now started when the trial did: its first report less the time it took
            first, last = rows[0], rows[-1]
            self._outbox.put(partial(
                self._open_child, cast(tune.experiment.Trial, trial), False,
                int((first.get("timestamp", 0) - first.get("time_total_s", 0)) * 1000)))
            for row in rows:
                self._outbox.put(partial(self._log_result, trial, row,
                                         int(row.get("timestamp", 0) * 1000)))
            self._outbox.put(partial(self._log_end, trial, result.error is not None,
                                     int(last.get("timestamp", 0) * 1000)))
        self._outbox.put(lambda: self.parent.finish("FINISHED"))  # found again: RUNNING
        self._outbox.drain(self.outage_timeout)

    def _log_end(self, trial, failed: bool, end_time: int) -> None:
        """The trial's end as Tune saw it (at ``end_time``), unless its run shows it already."""
        run = self.child(trial)
        status = run.client.get_run(run.run_id).info.status
        if failed and status != "FAILED":
            self._log_error(trial, error_text(trial), end_time)
        elif not failed and (status != "FINISHED" or not run.client.list_artifacts(
                run.run_id, schema.ARTIFACT_CHECKPOINT)):
            self._log_completion(trial, trial.checkpoint, end_time)

    def _log_result(self, trial, result: dict, timestamp: int) -> None:
        run = self.child(trial)
        run.log_history(result.get("history", []), timestamp)
        if "dataset_digest" in result:
            run.log_params({schema.DATASET_ID: result["dataset_id"]})
            run.log_dataset(result["dataset_id"], result["dataset_digest"], result["dataset_id"])
        run.set_tags({k: result[k] for k in schema.RUN_INFO if k in result})

    def _log_completion(self, trial, checkpoint: tune.Checkpoint | None, end_time: int) -> None:
        run = self.child(trial)
        if checkpoint is not None:
            with tempfile.TemporaryDirectory() as folder:
                run.log_artifact(checkpoint.to_directory(folder), schema.ARTIFACT_CHECKPOINT)
        run.finish("FINISHED", end_time)

    def _archive_progress(self) -> None:
        from tracking.archive import export_experiment

        try:
            export_experiment(self.parent.client, self.experiment, cast(Path, self.archive),
                              reuse=True)
        except OSError as error:  # the sweep goes on; its runs are in the store
            log.warning("could not write the archive of %s in %s (%s)", self.experiment,
                        self.archive, error)

    def _log_error(self, trial, error: str, end_time: int) -> None:
        run = self.child(trial)
        run.set_tags({schema.ERROR: error})
        run.finish("FAILED", end_time)


def _now_ms() -> int:
    """Now, as MLflow keeps times: milliseconds since the epoch."""
    return int(time.time() * 1000)


def stored_reports(path: Path) -> list[dict[str, Any]]:
    """A trial's reports as Tune's JSON logger keeps them (one line each; a line being written
    when the driver was killed is left out)."""
    try:
        text = path.read_text()
    except OSError:
        return []
    rows = []
    for line in text.split("\n")[:-1]:
        with contextlib.suppress(json.JSONDecodeError):
            rows.append(json.loads(line))
    return rows


def error_text(trial) -> str:
    """The tail of a failed trial's error file: its MLflow run's ``schema.ERROR`` tag."""
    error = getattr(trial, "error_file", None)
    if error:
        try:
            with open(error) as file:
                return file.read()[-4000:]
        except OSError:
            pass
    return "trial failed"
