"""A sweep's MLflow record as a text file that outlives its store, and back into a store.

A campaign's MLflow store and Ray storage live on one machine; when that machine is lost, so
is every finished sweep, unless its record was kept elsewhere. ``export_experiment`` writes an
experiment's runs (name, status, times, params, tags and the full history of every metric) to
one JSON-lines file, small enough to commit beside the report it feeds (``results/NAME/runs/``);
``restore_experiment`` recreates them in another store, parent and child runs linked again, so
the report rebuilt from the restored store is the report of the original. Artifacts
(checkpoints, configs, the report itself) and dataset inputs are not kept: the report is
rebuilt from the runs, and a checkpoint is for resuming a trial, which a finished sweep no
longer needs.

    python -m tracking.archive export --tracking-uri URI --experiment NAME --out DIR [--complete]
    python -m tracking.archive restore DIR/NAME.jsonl --tracking-uri URI
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mlflow import MlflowClient
from mlflow.entities import Metric, Param, Run
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

from preforl.errors import PreforlError
from tracking import schema
from tracking.mlflow_logger import (
    DEFAULT_TRACKING_URI,
    TrackingError,
    experiment_id,
    make_client,
    search_all_runs,
)

__all__ = ["FORMAT", "archive_folder", "archive_is_complete", "archive_path",
           "archived_finished_trials", "export_experiment", "finished_trials",
           "restore_experiment"]

FORMAT = 1  # the file's layout version, in its first line
_METRICS_PER_BATCH = 900  # MLflow takes at most 1000 metrics, 100 params, 100 tags per batch
_PER_BATCH = 100


def archive_folder(report_dir: Path) -> Path:
    """Where a campaign keeps its sweeps' archives: beside its report, to be committed with it."""
    return report_dir / "runs"


def finished_trials(client: MlflowClient, experiment: str) -> set[str]:
    """The trial keys (``schema.TRIAL_KEY``) of an experiment's FINISHED trial runs."""
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return set()
    return {run.data.tags[schema.TRIAL_KEY] for run in search_all_runs(client, [found.experiment_id])
            if run.info.status == "FINISHED" and schema.TRIAL_KEY in run.data.tags}


def archived_finished_trials(path: Path) -> set[str]:
    """The trial keys of an archive's FINISHED trial runs (those a restore brings back)."""
    _, records = _read(path)
    return {r["tags"][schema.TRIAL_KEY] for r in records if r["status"] == "FINISHED"
            and MLFLOW_PARENT_RUN_ID in r["tags"] and schema.TRIAL_KEY in r["tags"]}


def archive_path(folder: Path, experiment: str) -> Path:
    """Where ``export_experiment`` keeps an experiment in ``folder``."""
    return folder / f"{experiment}.jsonl"


def export_experiment(client: MlflowClient, experiment: str, folder: Path, *,
                      complete: bool = False, reuse: bool = False) -> Path:
    """Writes every run of ``experiment`` but the deleted ones to ``folder/EXPERIMENT.jsonl``
    (replaced atomically): a first line naming the experiment and its tags, then one line per
    run, ordered by start time and name so that exporting the same runs twice gives the same
    file. ``complete``: the sweep has finished (a campaign's archive of a sweep still running
    says False). ``reuse``: the metric histories of runs that had ended, with the same status
    and end time, when the file there was last written are taken from it instead of the
    store (a sweep's archive rewritten at every trial's end reads each history once)."""
    found = client.get_experiment_by_name(experiment)
    if found is None:
        raise TrackingError(f"no experiment {experiment!r} at "
                            f"{client.tracking_uri.partition('?')[0]} to export")
    runs = search_all_runs(client, [found.experiment_id])
    runs.sort(key=lambda run: (run.info.start_time or 0, run.info.run_name or "",
                               run.info.run_id))
    path = archive_path(folder, experiment)
    ended = _ended_runs(path, experiment) if reuse else {}
    lines = [{"format": FORMAT, "experiment": experiment, "complete": complete,
              "tags": dict(found.tags)}]
    lines += [_run_record(client, run, ended.get(
        (run.info.run_id, run.info.status, run.info.end_time))) for run in runs]
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(line, sort_keys=True) + "\n" for line in lines))
    tmp.replace(path)
    return path


def archive_is_complete(path: Path) -> bool:
    """Whether the archive holds a finished sweep (not one caught while it ran): its first
    line says so, and only that line is read (an archive holds a sweep's every metric point)."""
    with path.open() as file:
        header = json.loads(file.readline() or "{}")
    return bool(header.get("complete"))


def restore_experiment(client: MlflowClient, path: Path) -> str | None:
    """Recreates the experiment of an archive file with its runs, and returns its name; None
    (and nothing written) when the store already holds runs in an experiment of that name, so
    restoring twice never doubles a run. Of a sweep caught while it ran (not ``complete``),
    only the parent runs and the finished trial runs are restored: the others start over."""
    header, records = _read(path)
    if not header.get("complete"):
        records = [r for r in records
                   if MLFLOW_PARENT_RUN_ID not in r["tags"] or r["status"] == "FINISHED"]
    name = header["experiment"]
    existing = client.get_experiment_by_name(name)
    if existing is not None and search_all_runs(client, [existing.experiment_id], limit=1):
        return None
    exp_id = experiment_id(client, name)
    for key, value in header["tags"].items():
        client.set_experiment_tag(exp_id, key, value)
    new_ids: dict[str, str] = {}
    # parents first: a child's parent tag names the parent's new id
    for record in sorted(records, key=lambda r: MLFLOW_PARENT_RUN_ID in r["tags"]):
        tags = dict(record["tags"])
        parent = tags.get(MLFLOW_PARENT_RUN_ID)
        if parent is not None:
            if parent not in new_ids:
                raise PreforlError(f"{path}: run {record['run_name']!r} names a parent run "
                                   f"{parent} the file does not hold; the file is damaged")
            tags[MLFLOW_PARENT_RUN_ID] = new_ids[parent]
        run = client.create_run(exp_id, start_time=record["start_time"],
                                tags={k: v for k, v in tags.items() if k != MLFLOW_RUN_NAME},
                                run_name=record["run_name"])
        run_id = run.info.run_id
        new_ids[record["run_id"]] = run_id
        params = [Param(k, v) for k, v in record["params"].items()]
        for i in range(0, len(params), _PER_BATCH):
            client.log_batch(run_id, params=params[i : i + _PER_BATCH])
        metrics = [Metric(key, value, timestamp, step)
                   for key, points in record["metrics"].items()
                   for step, value, timestamp in points]
        for i in range(0, len(metrics), _METRICS_PER_BATCH):
            client.log_batch(run_id, metrics=metrics[i : i + _METRICS_PER_BATCH])
        if record["status"] == "RUNNING":
            client.update_run(run_id, status="RUNNING")
        else:
            client.set_terminated(run_id, status=record["status"], end_time=record["end_time"])
    return name


def _ended_runs(path: Path, experiment: str) -> dict[tuple[str, str, int], dict[str, Any]]:
    """The metric histories of the runs an archive holds ended (not RUNNING), by (run id,
    status, end time); none when there is no readable archive of ``experiment`` there."""
    try:
        header, records = _read(path)
    except PreforlError:
        return {}
    if header["experiment"] != experiment:
        return {}
    return {(r["run_id"], r["status"], r["end_time"]): r["metrics"] for r in records
            if r["status"] != "RUNNING" and r["end_time"] is not None}


def _run_record(client: MlflowClient, run: Run, metrics: dict[str, Any] | None = None
                ) -> dict[str, Any]:
    """An exported run; ``metrics``: its histories as an earlier export read them."""
    if metrics is None or set(metrics) != set(run.data.metrics):
        metrics = {}
        for key in sorted(run.data.metrics):
            history = client.get_metric_history(run.info.run_id, key)
            metrics[key] = sorted([m.step, m.value, m.timestamp] for m in history)
    return {"run_id": run.info.run_id, "run_name": run.info.run_name,
            "status": run.info.status, "start_time": run.info.start_time,
            "end_time": run.info.end_time, "params": dict(run.data.params),
            "tags": dict(run.data.tags), "metrics": metrics}


def _read(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    try:
        lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except OSError as error:
        raise PreforlError(f"cannot read the archive {path} ({error.strerror})") from None
    except json.JSONDecodeError as error:
        raise PreforlError(f"{path}: not an archive of tracking.archive ({error})") from None
    if not lines or lines[0].get("format") != FORMAT or "experiment" not in lines[0]:
        raise PreforlError(f"{path}: not an archive of tracking.archive (format {FORMAT}); "
                           f"write one with python -m tracking.archive export")
    return lines[0], lines[1:]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tracking.archive",
        description="Keep sweeps' MLflow runs as text files (to commit), and restore them.")
    commands = p.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="write experiments to DIR/NAME.jsonl")
    export.add_argument("--tracking-uri", default=DEFAULT_TRACKING_URI)
    export.add_argument("--experiment", action="append", required=True,
                        help="an MLflow experiment (a sweep's name); repeat for several")
    export.add_argument("--out", required=True, help="folder for the .jsonl files")
    export.add_argument("--complete", action="store_true",
                        help="the sweeps have finished: a restore brings back every run, and a "
                             "campaign counts them finished (without it: only their finished "
                             "trial runs, and a campaign runs the rest)")
    restore = commands.add_parser("restore", help="recreate archived experiments in a store")
    restore.add_argument("files", nargs="+", type=Path, help="NAME.jsonl files")
    restore.add_argument("--tracking-uri", default=DEFAULT_TRACKING_URI)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.command == "export":
            client = make_client(args.tracking_uri, must_exist=True)
            for name in args.experiment:
                print(export_experiment(client, name, Path(args.out), complete=args.complete))
        else:
            client = make_client(args.tracking_uri)
            for path in args.files:
                name = restore_experiment(client, path)
                print(f"{path}: restored {name}" if name else
                      f"{path}: left as it is (the store already has its experiment's runs)")
    except PreforlError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
