"""A sweep logging to a real ``mlflow server`` on 127.0.0.1 (runs, metrics, artifacts)."""

import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from mlflow import MlflowClient

from sweeps.run import main
from tests.test_sweeps import LOCAL, children, local_ray  # noqa: F401  (fixture)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def mlflow_server(tmp_path):
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", f"sqlite:///{tmp_path}/server.db", "--workers", "1",
         "--artifacts-destination", str(tmp_path / "artifacts")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 120
        while True:
            try:
                urllib.request.urlopen(uri + "/health", timeout=2).read()
                break
            except OSError:
                if time.time() > deadline or server.poll() is not None:
                    raise RuntimeError("mlflow server did not start") from None
                time.sleep(0.5)
        yield uri, Path(tmp_path / "artifacts")
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_sweep_logs_to_a_tracking_server(local_ray, mlflow_server, tmp_path):  # noqa: F811
    uri, artifacts = mlflow_server
    assert main([*LOCAL, "--algos", "bc", "--seeds", "1", "--storage", str(tmp_path / "ray"),
                 "--tracking-uri", uri, "--experiment", "server"]) == 0
    client, kids = children(uri, "server")
    assert len(kids) == 1 and kids[0].info.status == "FINISHED"
    run_id = kids[0].info.run_id
    assert [m.step for m in client.get_metric_history(run_id, "eval/score")] == [10, 20]
    assert [a.path for a in MlflowClient(uri).list_artifacts(run_id, "checkpoint")] == [
        "checkpoint/checkpoint.pt"]
    assert list(artifacts.rglob("checkpoint.pt"))  # stored by the server, not the client
