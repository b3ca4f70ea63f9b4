"""MLflow adapter for ``preforl.logger.Logger``, and the run schema of ``docs/architecture.md``.

mlflow is imported only in ``tracking/``. Runs are found again by tags, never by random names:
a sweep's parent run by ``sweep``, a trial's child run by ``trial_key`` under its parent, so a
resumed sweep continues the same runs instead of creating duplicates.

Schema: one parent run per sweep, one child run per trial (tag ``mlflow.parentRunId``), tagged
``suite``, ``task``, ``algo``, ``ablation``; params are the hyperparameters plus ``dataset_id``;
metrics ``train/*`` and ``eval/*`` with their gradient step.
"""

from __future__ import annotations

import json
import logging
import math
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mlflow import MlflowClient
from mlflow.entities import Dataset, DatasetInput, Metric, Param, Run, RunTag
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

from preforl.errors import PreforlError
from tracking import schema
from tracking.store import open_sqlite_store, sqlite_database

__all__ = ["DEFAULT_TRACKING_URI", "MlflowLogger", "TRACKING_SCHEMES", "TrackingError",
           "WEB_SCHEMES", "experiment_id", "find_or_create_run", "git_commit", "make_client",
           "param_text", "search_all_runs"]

DEFAULT_TRACKING_URI = "sqlite:///runs/mlflow.db"
_BATCH = 900  # MLflow accepts at most 1000 metrics per log_batch
log = logging.getLogger(__name__)


class TrackingError(PreforlError):
    """The tracking server cannot be reached or used."""


class MlflowLogger:
    """Writes one run's params, metrics and artifacts through an ``MlflowClient``."""

    def __init__(self, client: MlflowClient, run_id: str) -> None:
        self.client = client
        self.run_id = run_id
        self._points: dict[tuple[str, int], float] | None = None  # (key, step) -> value held

    def log_params(self, params: dict[str, Any]) -> None:
        logged = self.client.get_run(self.run_id).data.params
        fresh = [Param(k, param_text(v)) for k, v in params.items() if k not in logged]
        for i in range(0, len(fresh), 100):
            self.client.log_batch(self.run_id, params=fresh[i : i + 100])

    def log_metrics(self, metrics: dict[str, float], step: int, timestamp: int | None = None) -> None:
        """``timestamp`` (ms, default now) makes a retried write idempotent: MLflow stores a
        metric with the same key, value, step and timestamp once."""
        now = int(time.time() * 1000) if timestamp is None else timestamp
        entries = [Metric(k, float(v), now, int(step)) for k, v in metrics.items()]
        for i in range(0, len(entries), _BATCH):
            self.client.log_batch(self.run_id, metrics=entries[i : i + _BATCH])

    def log_history(self, points: Iterable[dict[str, Any]], timestamp: int) -> None:
        """Logs ``points`` (``{"step": n, key: value, ...}`` each) with ``timestamp``, one point
        per metric and step: a (key, step) the run already holds (read from MLflow the first
        time, so also after a driver restart) is not logged again. A sweep's trial resumed from
        a checkpoint older than its run's record (a killed driver: Tune saves its state every
        few seconds, the driver logs every report) reports those steps again, and MLflow would
        keep both points (it stores one per key, step, timestamp and value). A replayed step
        whose value differs keeps its first value, with a warning: the run did not reproduce
        itself."""
        logged = self._logged_points()
        for point in points:
            values = dict(point)
            step = int(values.pop("step"))
            fresh = {}
            for key, value in values.items():
                if (key, step) not in logged:
                    fresh[key] = float(value)
                elif not _same_value(logged[(key, step)], float(value)):
                    log.warning("run %s: %s = %r at step %d again, %r the first time; the first "
                                "value stays (the run did not reproduce itself)", self.run_id,
                                key, value, step, logged[(key, step)])
            if fresh:
                self.log_metrics(fresh, step, timestamp)
                logged.update({(key, step): value for key, value in fresh.items()})

    def _logged_points(self) -> dict[tuple[str, int], float]:
        if self._points is None:
            keys = self.client.get_run(self.run_id).data.metrics
            self._points = {(key, metric.step): metric.value for key in keys
                            for metric in self.client.get_metric_history(self.run_id, key)}
        return self._points

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        path = Path(path)
        if path.is_dir():
            self.client.log_artifacts(self.run_id, str(path), artifact_path)
        else:
            self.client.log_artifact(self.run_id, str(path), artifact_path)

    def set_tags(self, tags: dict[str, Any]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_dataset(self, dataset_id: str, digest: str, source: str) -> None:
        dataset = Dataset(name=dataset_id, digest=digest, source_type="minari",
                          source=json.dumps({"uri": source}))
        self.client.log_inputs(self.run_id, datasets=[DatasetInput(dataset)])

    def log_config(self, config: dict[str, Any]) -> None:
        """The resolved config as ``config.json``, next to the flat params."""
        self.client.log_dict(self.run_id, config, "config.json")

    def finish(self, status: str = "FINISHED", end_time: int | None = None) -> None:
        """Ends the run at ``end_time`` (ms since the epoch; default now)."""
        self.client.set_terminated(self.run_id, status, end_time)

    def close(self) -> None:
        pass


WEB_SCHEMES = ("http", "https")
TRACKING_SCHEMES = (*WEB_SCHEMES, "sqlite", "postgresql", "mysql", "mssql", "databricks")


def make_client(tracking_uri: str, *, must_exist: bool = False) -> MlflowClient:
    """A client for ``tracking_uri``, checked first: an unreachable server fails at once with
    a message, instead of retrying for minutes inside the first logging call. A sqlite store
    is made if missing, unless ``must_exist`` (a reader's missing store is a wrong path)."""
    scheme = (tracking_uri.partition("://")[0].partition("+")[0] if "://" in tracking_uri
              else tracking_uri)  # postgresql+psycopg2://...; "databricks" alone
    if scheme not in TRACKING_SCHEMES:
        raise TrackingError(
            f"--tracking-uri {tracking_uri}: MLflow 3 keeps runs in a database or behind a "
            f"server; use sqlite:///PATH (e.g. {DEFAULT_TRACKING_URI}), http(s)://HOST:PORT or "
            f"a database URI ({', '.join(s for s in TRACKING_SCHEMES if s not in WEB_SCHEMES)})")
    if scheme in WEB_SCHEMES:
        try:
            with urllib.request.urlopen(tracking_uri.rstrip("/") + "/health", timeout=5) as reply:
                reply.read()
        except (urllib.error.URLError, OSError) as error:
            reason = getattr(error, "reason", error)
            raise TrackingError(
                f"cannot reach the MLflow tracking server at {tracking_uri} ({reason}); start it "
                f"(mlflow server --host 127.0.0.1 --port PORT ...) or pass another --tracking-uri"
            ) from None
    elif scheme == "sqlite":
        database = sqlite_database(tracking_uri)
        if must_exist and database is not None and not database.is_file():
            raise TrackingError(f"no MLflow store at {tracking_uri} ({database.resolve()} does "
                                f"not exist); pass the --tracking-uri the sweep logged to")
        return open_sqlite_store(tracking_uri)
    return MlflowClient(tracking_uri=tracking_uri)


def experiment_id(client: MlflowClient, name: str) -> str:
    """The experiment's id, created if needed. With a sqlite store its artifacts go next to
    the database (``<db folder>/mlartifacts/<name>``), not into ``./mlruns`` of whatever
    folder the sweep was started from. It is tagged as a model-training experiment
    (``schema.EXPERIMENT_KIND``), also when found again."""
    kind = {schema.EXPERIMENT_KIND: schema.TRAINING_KIND}
    experiment = client.get_experiment_by_name(name)
    if experiment:
        if experiment.tags.get(schema.EXPERIMENT_KIND) != schema.TRAINING_KIND:
            client.set_experiment_tag(experiment.experiment_id, schema.EXPERIMENT_KIND,
                                      schema.TRAINING_KIND)
        return experiment.experiment_id
    location = None
    database = sqlite_database(client.tracking_uri)  # the URI may carry ?timeout=
    if database is not None:
        location = (database.resolve().parent / "mlartifacts" / name).as_uri()
    return client.create_experiment(name, artifact_location=location, tags=kind)


def search_all_runs(client: MlflowClient, experiment_ids: list[str], *,
                    limit: int | None = None) -> list[Run]:
    """Every run of the experiments but the deleted ones, page after page (a search answers
    1000 at most); with ``limit``, the first ``limit`` found."""
    runs: list[Run] = []
    token = None
    while True:
        page = client.search_runs(experiment_ids, max_results=min(limit or 1000, 1000),
                                  page_token=token)
        runs.extend(page)
        token = page.token
        if not token or (limit is not None and len(runs) >= limit):
            return runs[:limit]


def find_or_create_run(
    client: MlflowClient,
    experiment: str,
    *,
    key_tag: str,
    key: str,
    run_name: str,
    tags: dict[str, Any],
    parent_run_id: str | None = None,
    reopen: bool = True,
    start_time: int | None = None,
) -> MlflowLogger:
    """The run tagged ``key_tag = key`` (under ``parent_run_id``), created if there is none
    (started at ``start_time``, ms since the epoch; default now); a run found again keeps its
    start and is set back to RUNNING (``reopen``) or left as it is."""
    filters = [f"tags.{key_tag} = '{key}'"]
    if parent_run_id:
        filters.append(f"tags.`{MLFLOW_PARENT_RUN_ID}` = '{parent_run_id}'")
    found = client.search_runs([experiment], " and ".join(filters), max_results=1)
    if found:
        if reopen:
            client.update_run(found[0].info.run_id, status="RUNNING")
        return MlflowLogger(client, found[0].info.run_id)
    all_tags = {key_tag: key, MLFLOW_RUN_NAME: run_name, **tags}
    if parent_run_id:
        all_tags[MLFLOW_PARENT_RUN_ID] = parent_run_id
    run = client.create_run(experiment, start_time=start_time,
                            tags={k: str(v) for k, v in all_tags.items()}, run_name=run_name)
    return MlflowLogger(client, run.info.run_id)


def git_commit() -> str:
    """The commit of the working tree this code runs from ('unknown' outside git)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=5,
                              check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _same_value(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def param_text(value: Any) -> str:
    """A param as MLflow keeps it: lists and tuples comma-joined, the rest ``str``."""
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return str(value)
