"""What a sweep checks before Ray starts a trial, each failure one message naming the fix:
the datasets its trials read are on disk, its folders can be written, the tracking store
answers, and the Ray cluster it names is reachable (then joined, or a local Ray started).
Generated datasets are not made here: each trial makes (or reads from the cache) the one it
needs on the node it runs on; ``generated_datasets`` lists them for ``--dry-run``."""

from __future__ import annotations

import argparse
import os
import socket
from collections.abc import Iterable
from pathlib import Path

from preforl.data.minari_store import datasets_root
from preforl.errors import DatasetError, PreforlError
from preforl.suites import Suite
from sweeps.space import TrialSpec
from tracking.mlflow_logger import DEFAULT_TRACKING_URI, make_client

__all__ = ["check_datasets", "check_reachable", "checked_tracking_uri", "generated_datasets",
           "ray_address", "start_ray", "tracking_uri_of", "worker_logs", "writable_folder"]


def ray_address(args: argparse.Namespace) -> str | None:
    return args.address or os.environ.get("RAY_ADDRESS")


def tracking_uri_of(args: argparse.Namespace) -> str:
    """The MLflow URI a sweep logs to: ``--tracking-uri``, else $MLFLOW_TRACKING_URI, else the
    default store."""
    uri: str = args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)
    return uri


def checked_tracking_uri(args: argparse.Namespace) -> str:
    """The MLflow URI, checked now: an unusable one fails before Ray starts."""
    uri = tracking_uri_of(args)
    make_client(uri).search_experiments(max_results=1)
    return uri


def check_datasets(sweeps: Iterable[tuple[Suite, list[str]]]) -> None:
    """Every published dataset the sweeps' (suite, tasks) read is on disk, or one message with
    the commands that fetch them."""
    missing = sorted({did for suite, tasks in sweeps for task in tasks
                      for did in suite.missing_datasets(task)})
    if missing:
        commands = " && ".join(f"minari download {did}" for did in missing)
        raise DatasetError(
            f"{len(missing)} Minari dataset(s) of this sweep are not on disk (datasets folder "
            f"{datasets_root()}, set by MINARI_DATASETS_PATH): {', '.join(missing)}. Fetch "
            f"them with: {commands}")


def generated_datasets(sweeps: Iterable[tuple[Suite, list[TrialSpec]]]) -> list[str]:
    """The ids of the generated datasets the sweeps' trials read, in trial order: one per task
    (and observations) with ``dataset_seed`` fixed, one per task and seed with
    ``dataset_seed=seed``. Published datasets are ``check_datasets``'s."""
    ids: dict[str, None] = {}
    for suite, trials in sweeps:
        for trial in trials:
            config = trial.config(suite)
            dataset_id = suite.for_obs(config.obs).dataset_id
            if dataset_id is not None:
                ids[dataset_id(trial.task, config.data_seed)] = None
    return list(ids)


def writable_folder(path: str | Path, option: str) -> Path:
    """``path`` made if missing, or a message naming ``option`` when it cannot be."""
    folder = Path(path).expanduser().resolve()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise PreforlError(f"cannot create {option} {folder} ({error.strerror}); pass a "
                           f"writable folder") from None
    return folder


def start_ray(address: str | None, num_cpus: int | None) -> None:
    """Joins the cluster at ``address``, or starts a local Ray of ``num_cpus`` CPUs.

    What the trials' processes print stays off the terminal: a cluster's is sent to this
    driver, which writes it to the sweep's ``driver.log`` while Tune runs
    (``sweeps.live.driver_log``); a local Ray's stays in its worker log files on this
    machine (``worker_logs``). A local Ray also starts no idle workers ahead of the first
    task (``prestart_worker_first_driver``): the raylet stops them seconds later as idle, and
    one stopped in mid-start printed ``SIGABRT`` / ``Fatal Python error: Aborted`` for
    nothing. Failed trials still reach the user through Tune (their errors travel with the
    results; ``sweeps/outcome.py`` prints them)."""
    import ray

    if ray.is_initialized():
        return
    try:
        if address:
            check_reachable(address)
            ray.init(address=address, log_to_driver=True)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                     _system_config={"prestart_worker_first_driver": False})
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise PreforlError(f"cannot connect to the Ray cluster at {address!r} ({error}); check "
                           f"--address/RAY_ADDRESS (ray status shows a running cluster's "
                           f"address) or omit it to start a local Ray") from None


def worker_logs() -> str:
    """The folder of the local Ray's log files, where its workers' stdout and stderr go
    (``worker-*.out``, ``worker-*.err``)."""
    import ray

    # ignore: private, but no public API names the session's folder
    return str(ray._private.worker._global_node.get_logs_dir_path())  # type: ignore[attr-defined]


def check_reachable(address: str) -> None:
    """Fails in seconds on a HOST:PORT nobody listens on (ray.init would wait for minutes)."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if address == "auto" or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as error:
        raise ConnectionError(f"nothing listens at {host}:{port}: {error.strerror or error}") from None
