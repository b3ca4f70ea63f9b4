"""The deployed topology without Docker: a ``ray start`` head and worker node and an ``mlflow
server`` on loopback, with ``sweeps/run.py --address ... --tracking-uri http://...`` as the
driver; then the faults a lab sees: the tracking server down mid-sweep, a worker node killed.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import sweep_runs
from tests.servers import ROOT, RayCluster, mlflow_server, stop_process_tree, wait_until  # noqa: F401
from tests.test_sweeps import TINY


@pytest.fixture
def node_env(tmp_path):
    """The environment of the Ray nodes and the driver (inherited by Ray's workers)."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    return {**env, "MINARI_DATASETS_PATH": str(tmp_path / "datasets"), "PYTHONPATH": str(ROOT)}


@pytest.fixture
def cluster(node_env):
    """A head and one worker node with 1 CPU each: two 1-CPU trials run one per node."""
    started = time.perf_counter()
    nodes = RayCluster(workers=1, num_cpus=1, env=node_env)
    try:
        print(f"[timing] ray cluster start: {time.perf_counter() - started:.1f} s")
        yield nodes
    finally:
        started = time.perf_counter()
        nodes.stop()
        print(f"[timing] ray cluster stop: {time.perf_counter() - started:.1f} s")


@pytest.fixture
def start_sweep(cluster, mlflow_server, node_env, tmp_path):  # noqa: F811
    """Starts ``sweeps/run.py`` against the cluster and the server; killed at teardown."""
    drivers = []

    def start(*extra: str) -> subprocess.Popen:
        argv = [sys.executable, "sweeps/run.py", *TINY, "--algos", "bc", "--seeds", "2",
                "--eval-workers", "0", "--address", cluster.address,
                "--tracking-uri", mlflow_server.uri, "--storage", str(tmp_path / "ray"),
                "--experiment", "deploy", *extra]
        with open(tmp_path / "driver.log", "w") as log:
            drivers.append(subprocess.Popen(argv, cwd=ROOT, env=node_env, stdout=log,
                                            stderr=subprocess.STDOUT, start_new_session=True))
        return drivers[-1]

    try:
        yield start
    finally:
        for driver in drivers:
            stop_process_tree(driver)


def finish_sweep(driver, tmp_path, timeout=400) -> str:
    """Waits for the driver to exit 0 and returns what it printed."""
    driver.wait(timeout=timeout)
    output = (tmp_path / "driver.log").read_text()
    assert driver.returncode == 0, output[-4000:]
    return output


def reports(tmp_path, trial_key) -> list[dict]:
    """What the trial reported to Tune (one JSON line per report), as Ray stored it."""
    path = tmp_path / "ray" / "deploy" / trial_key / "result.json"
    lines = path.read_text().splitlines(keepends=True) if path.exists() else []
    return [json.loads(line) for line in lines if line.endswith("\n")]  # not a line being written


def all_reports(tmp_path) -> list[dict]:
    return [r for trial in (tmp_path / "ray" / "deploy").glob("metaworld-*")
            for r in reports(tmp_path, trial.name)]


def assert_runs_hold_every_reported_metric(uri, tmp_path, trials=2):
    """Every trial's run is FINISHED, holds each metric point its reports carried (same step,
    same value, nothing extra) and its checkpoint."""
    client, _, kids = sweep_runs(uri, "deploy")
    assert len(kids) == trials and all(r.info.status == "FINISHED" for r in kids)
    for run in kids:
        expected = {(key, point["step"], value) for report in reports(tmp_path, run.info.run_name)
                    for point in report["history"] for key, value in point.items() if key != "step"}
        logged = {(key, m.step, m.value) for key in {k for k, _, _ in expected}
                  for m in client.get_metric_history(run.info.run_id, key)}
        assert expected and logged == expected, run.info.run_name
        assert [a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")] == [
            "checkpoint/checkpoint.pt"]
    return kids


@pytest.mark.slow  # ray start head and node, an mlflow server; test_sweeps_server keeps the server
def test_sweep_on_a_ray_cluster_with_a_tracking_server(cluster, mlflow_server, start_sweep,  # noqa: F811
                                                       tmp_path):
    started = time.perf_counter()
    driver = start_sweep()
    finish_sweep(driver, tmp_path)
    print(f"[timing] sweep (driver run): {time.perf_counter() - started:.1f} s")
    started = time.perf_counter()
    kids = assert_runs_hold_every_reported_metric(mlflow_server.uri, tmp_path)
    assert {r.data.tags["node_id"] for r in kids} == {n.node_id() for n in cluster.nodes}
    assert len(list(mlflow_server.artifacts.rglob("checkpoint.pt"))) == 2  # on the server
    print(f"[timing] checks: {time.perf_counter() - started:.1f} s")


@pytest.mark.slow
def test_tracking_server_outage_mid_sweep_loses_no_metrics(mlflow_server, start_sweep,  # noqa: F811
                                                           tmp_path):
    driver = start_sweep("--set", "steps=60")
    wait_until(lambda: all_reports(tmp_path), "first report", timeout=300, process=driver)
    mlflow_server.stop(signal.SIGKILL)
    down_at, down_since = len(all_reports(tmp_path)), time.perf_counter()
    # Down while the trials go on: their next reports are queued by the driver.
    wait_until(lambda: len(all_reports(tmp_path)) >= down_at + 2 or driver.poll() is not None,
               "reports during the outage", timeout=300)
    mlflow_server.start()  # same port, same stores
    print(f"[fault] tracking server killed after {down_at} of 12 reports, restarted after "
          f"{len(all_reports(tmp_path))} ({time.perf_counter() - down_since:.0f} s down)")
    output = finish_sweep(driver, tmp_path)
    assert "does not answer; queueing writes" in output and "is back after" in output
    assert_runs_hold_every_reported_metric(mlflow_server.uri, tmp_path)


@pytest.mark.slow
def test_killed_worker_node_has_its_trial_rescheduled(cluster, mlflow_server, start_sweep,  # noqa: F811
                                                      tmp_path):
    worker = cluster.nodes[1]
    worker_id, head_id = worker.node_id(), cluster.head.node_id()
    driver = start_sweep("--set", "steps=100", "--max-failures", "2")
    on_worker = wait_until(lambda: [r for r in all_reports(tmp_path) if r["node_id"] == worker_id],
                           "a report from the worker node", timeout=300, process=driver)
    worker.raylet().kill()  # the node dies in the middle of its trial
    finish_sweep(driver, tmp_path)
    moved = reports(tmp_path, on_worker[0]["config"]["spec"]["key"])
    print(f"[fault] worker node killed after step {on_worker[-1]['step']}; the trial's reports: "
          f"{[(r['step'], 'worker' if r['node_id'] == worker_id else 'head') for r in moved]}")
    assert moved[-1]["node_id"] == head_id  # finished on the surviving node
    steps = [r["step"] for r in moved]
    assert steps[-1] == 100 and steps == sorted(steps)  # went on from its last checkpoint
    assert_runs_hold_every_reported_metric(mlflow_server.uri, tmp_path)
