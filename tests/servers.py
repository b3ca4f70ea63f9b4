"""Real servers for tests, on loopback: an ``mlflow server`` and a ``ray start`` cluster.

Every process is started in its own session and stopped by its id (its process group and the
children it spawned), never by name: other Ray clusters on the machine are left alone.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import psutil
import pytest

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(check, what: str, timeout: float = 120, process: subprocess.Popen | None = None):
    """Polls ``check()`` until it returns a truthy value; fails if ``process`` exits first."""
    deadline = time.time() + timeout
    while True:
        value = check()
        if value:
            return value
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"{what}: the process exited with {process.returncode}")
        if time.time() > deadline:
            raise TimeoutError(f"{what}: not after {timeout:.0f} s")
        time.sleep(0.5)


def stop_process_tree(process: subprocess.Popen, sig: int = signal.SIGTERM, grace: float = 15) -> None:
    """``sig`` to the process, its group and every descendant, then SIGKILL what is left."""
    try:
        family = [psutil.Process(process.pid), *psutil.Process(process.pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        family = []
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, sig)
    for proc in family:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.send_signal(sig)
    _, alive = psutil.wait_procs(family, timeout=grace)
    for proc in alive:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
    psutil.wait_procs(alive, timeout=grace)
    process.wait(timeout=grace)


class MlflowServer:
    """``mlflow server`` on 127.0.0.1 with a sqlite store and proxied artifacts under ``root``;
    ``stop()`` and ``start()`` again keep the port and the stores (an outage, then a restart)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.port = free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.artifacts = self.root / "artifacts"
        self.log = self.root / "server.log"  # what the server prints, every start appended
        self.process: subprocess.Popen | None = None

    def start(self) -> MlflowServer:
        # No job runner: it starts eight consumer processes that these tests never use.
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.log, "a") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1",
                 "--port", str(self.port), "--backend-store-uri",
                 f"sqlite:///{self.root}/server.db", "--artifacts-destination",
                 str(self.artifacts), "--workers", "1"],
                env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            wait_until(self.healthy, "mlflow server start", process=self.process)
        except BaseException:
            self.stop()
            raise
        return self

    def healthy(self) -> bool:
        try:
            urllib.request.urlopen(self.uri + "/health", timeout=2).read()
            return True
        except OSError:
            return False

    def stop(self, sig: int = signal.SIGTERM) -> None:
        """SIGTERM: a clean shutdown; SIGKILL: a crash."""
        if self.process is not None:
            stop_process_tree(self.process, sig)
            self.process = None


@pytest.fixture
def mlflow_server(tmp_path):
    started = time.perf_counter()
    server = MlflowServer(tmp_path / "mlflow").start()
    try:
        print(f"\n[timing] mlflow server start: {time.perf_counter() - started:.1f} s")
        yield server
    finally:
        server.stop()


class RayNode:
    """One ``ray start --block`` node on 127.0.0.1 with its own ports and temp dir."""

    def __init__(self, temp_dir: Path, num_cpus: int, head_address: str | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.temp_dir = temp_dir
        self.node_manager_port = free_port()
        self.port = None if head_address else free_port()
        self.address = head_address or f"127.0.0.1:{self.port}"
        role = (["--address", head_address] if head_address else
                ["--head", "--port", str(self.port), "--include-dashboard", "false",
                 "--dashboard-port", str(free_port())])
        command = ["ray", "start", "--block", *role, "--node-ip-address", "127.0.0.1",
                   "--num-cpus", str(num_cpus), "--temp-dir", str(temp_dir),
                   "--node-manager-port", str(self.node_manager_port),
                   "--object-manager-port", str(free_port()),
                   "--dashboard-agent-listen-port", str(free_port()),
                   "--dashboard-agent-grpc-port", str(free_port()),
                   "--runtime-env-agent-port", str(free_port()),
                   "--metrics-export-port", str(free_port()),
                   "--object-store-memory", str(200 * 2**20), "--disable-usage-stats"]
        temp_dir.mkdir(parents=True, exist_ok=True)
        with open(temp_dir / "ray-start.log", "w") as log:
            self.process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT,
                                            start_new_session=True)

    def raylet(self) -> psutil.Process | None:
        """This node's raylet (found by its node manager port among our descendants)."""
        with contextlib.suppress(psutil.NoSuchProcess):
            for proc in psutil.Process(self.process.pid).children(recursive=True):
                with contextlib.suppress(psutil.Error):
                    if f"--node_manager_port={self.node_manager_port}" in proc.cmdline():
                        return proc
        return None

    def node_id(self) -> str:
        """The id Ray gave this node (from its raylet's log)."""
        log = self.temp_dir / "session_latest" / "logs" / "raylet.out"
        found = wait_until(lambda: log.exists() and re.search(r"node_id=([0-9a-f]{56})",
                                                              log.read_text()), "raylet node id")
        return found.group(1)

    def stop(self) -> None:
        """Stops the node's processes, also those left behind when its raylet was killed."""
        stop_process_tree(self.process)
        for proc in psutil.process_iter():
            with contextlib.suppress(psutil.Error):
                if any(str(self.temp_dir) in arg for arg in proc.cmdline()):
                    proc.kill()


class RayCluster:
    """A Ray head and ``workers`` more nodes, each with ``num_cpus`` CPUs, on loopback. Their
    temp dirs live under a short folder of /tmp: Ray's socket paths must fit in 107 bytes."""

    def __init__(self, workers: int = 1, num_cpus: int = 1,
                 env: dict[str, str] | None = None) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))
        self.env = env
        self.num_cpus = num_cpus
        self.head = RayNode(self.root / "head", num_cpus, env=env)
        self.nodes = [self.head]
        self.address = self.head.address
        try:
            wait_until(lambda: self._alive_nodes() >= 1, "ray head start",
                       process=self.head.process)
            for _ in range(workers):
                self.add_node()
        except BaseException:
            self.stop()
            raise

    def add_node(self) -> RayNode:
        node = RayNode(self.root / f"node{len(self.nodes)}", self.num_cpus, self.address, self.env)
        self.nodes.append(node)
        expected = len(self.nodes)
        wait_until(lambda: self._alive_nodes() >= expected, "ray node start", process=node.process)
        return node

    def _alive_nodes(self) -> int:
        """Nodes in the "Active:" part of ``ray status`` (read from the head's GCS)."""
        try:
            proc = subprocess.run(["ray", "status", "--address", self.address],
                                  capture_output=True, text=True, timeout=60, env=self.env)
        except subprocess.TimeoutExpired:  # the GCS is not up yet
            return 0
        active = proc.stdout.partition("Active:")[2].partition("Pending:")[0]
        return active.count(" node_") if proc.returncode == 0 else 0

    def stop(self) -> None:
        for node in reversed(self.nodes):
            node.stop()
        shutil.rmtree(self.root, ignore_errors=True)
