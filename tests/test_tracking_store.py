"""A new sqlite MLflow store opened by several processes at the same moment is created once."""

import multiprocessing
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

import mlflow.store.tracking.sqlalchemy_store  # noqa: F401  (imported before the workers fork)
import pytest
from mlflow import MlflowClient

from tracking.mlflow_logger import make_client
from tracking.store import BUSY_TIMEOUT_S

ROOT = Path(__file__).resolve().parents[1]


def _open_and_search(uri: str, barrier, errors) -> None:
    barrier.wait()
    try:
        make_client(uri).search_experiments(max_results=1)
    except Exception:
        errors.put(traceback.format_exc())


def test_processes_opening_a_new_store_at_once_all_succeed(tmp_path):
    """Without the lock beside the database, MLflow's migrations run in several processes at
    once and some of them fail (alembic CommandError, duplicate column, no such index)."""
    uri = f"sqlite:///{tmp_path}/new/mlflow.db"
    context = multiprocessing.get_context("fork")  # with mlflow imported: they start at once
    barrier, errors = context.Barrier(6), context.Queue()
    workers = [context.Process(target=_open_and_search, args=(uri, barrier, errors))
               for _ in range(6)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(timeout=120)
    failures = [errors.get() for _ in range(errors.qsize())]
    assert not failures, failures[0]
    assert [w.exitcode for w in workers] == [0] * 6
    assert (tmp_path / "new" / "mlflow.db.lock").exists()
    client = make_client(uri)  # its connections wait for a busy database
    assert client.tracking_uri == f"{uri}?timeout={BUSY_TIMEOUT_S}"
    assert [e.name for e in client.search_experiments()] == ["Default"]
    assert make_client(f"{uri}?timeout=5").tracking_uri == f"{uri}?timeout=5"  # the user's


def fake_trial(trial):
    """A trial that reports one evaluated step at once (the race is in opening the store)."""
    from ray import tune

    history = [{"step": 10, "train/loss": 0.5}, {"step": 10, "eval/score": 1.0}]
    tune.report({"step": 10, "eval/score": 1.0, "history": history})


SWEEP = ("import sys; from sweeps.run import main; from tests.test_tracking_store import "
         "fake_trial; sys.exit(main(sys.argv[1:], trainable=fake_trial))")
READER = """\
import contextlib, io, sys, time
from tracking.report import main
deadline = time.time() + 300
while True:  # polls the store from before it exists until the sweeps' runs are there
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(sys.argv[1:])
    if code == 0 or time.time() > deadline:
        sys.stderr.write(err.getvalue())
        sys.exit(code)
    time.sleep(0.1)
"""


@pytest.mark.slow  # about a minute on 2 cores: two local Rays
def test_two_sweeps_and_a_report_started_together_on_a_new_store(tmp_path):
    """Both sweeps open the store before starting Ray; the reader rebuilds the report from
    before the store exists until a sweep's runs are there."""
    uri = f"sqlite:///{tmp_path}/runs/mlflow.db"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MINARI_DATASETS_PATH": str(tmp_path / "data")}
    env.pop("RAY_ADDRESS", None)  # each sweep starts its own local Ray
    sweeps = {name: [sys.executable, "-c", SWEEP, "--suite", "metaworld", "--tasks",
                     "button-press", "--profile", "quick", "--algos", "bc", "--seeds", "2",
                     "--num-cpus", "1", "--eval-workers", "0", "--max-failures", "0",
                     "--storage", str(tmp_path / name / "ray"), "--tracking-uri", uri,
                     "--experiment", name] for name in ("a", "b")}
    reader = [sys.executable, "-c", READER, "--tracking-uri", uri, "--experiment", "a",
              "--experiment", "b", "--out", str(tmp_path / "report"), "--no-log"]
    started = time.time()
    procs = {name: subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, argv in [*sweeps.items(), ("report", reader)]}
    outputs = {name: proc.communicate(timeout=400) for name, proc in procs.items()}
    print(f"3 processes in {time.time() - started:.0f} s")
    for name, proc in procs.items():
        out, err = outputs[name]
        assert proc.returncode == 0, f"{name} exited {proc.returncode}:\n{err[-4000:]}"
        assert "Traceback" not in err, f"{name}:\n{err[-4000:]}"
    client = MlflowClient(uri)
    for name in ("a", "b"):
        assert f"MLflow: experiment {name!r} at {uri}\n" in outputs[name][0]  # the plain URI
        runs = client.search_runs([client.get_experiment_by_name(name).experiment_id])
        kids = [r for r in runs if "trial_key" in r.data.tags]
        assert sorted(r.info.run_name for r in kids) == [
            f"metaworld-button-press-bc-seed{s}" for s in (0, 1)]
        assert all(r.info.status == "FINISHED" for r in runs)
    assert (tmp_path / "report" / "report.md").exists()
