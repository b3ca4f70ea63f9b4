"""The chaos harness's side: a sweep's driver process (``Driver``, started again with
``--resume``), its trials' events read as they grow (``Events``), and the ``Injector``, which
injects one fault after another at moments drawn from its ``random.Random`` and records each as
a ``Fault`` (what was wanted, what it hit, when). The kinds, and what "hit" means, are described
in ``tests/chaos.py``."""

from __future__ import annotations

import contextlib
import json
import random
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("train", "eval", "checkpoint", "driver", "tracking")
QUEUE_WAIT_S = 60.0  # how long a driver-in-outage fault waits for the driver to queue a write
SERVER_DOWN = "does not answer; queueing writes"  # tracking/outbox.py's warnings
SERVER_BACK = "the queued writes are logged"


@dataclass
class Fault:
    """One injected fault: what was wanted, what it hit, and when (s after the sweep began)."""

    kind: str
    at: float
    detail: str = ""  # e.g. the phase the killed process was in, the outage's length
    trial: str = ""
    step: int | None = None

    @property
    def hit(self) -> str:
        """The kind this fault counts as (a worker kill: the phase its process died in)."""
        if self.kind in ("train", "eval", "checkpoint"):
            return self.detail.split(":")[0].split(" ")[0]
        return self.kind


class Events:
    """``events.jsonl`` read as it grows."""

    def __init__(self, path: Path) -> None:
        self.path, self.offset, self.all = path, 0, []
        self.last: dict[int, dict[str, Any]] = {}

    def poll(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        with open(self.path, "rb") as file:
            file.seek(self.offset)
            data = file.read()
        complete = data[: data.rfind(b"\n") + 1]
        self.offset += len(complete)
        new = [json.loads(line) for line in complete.decode().splitlines() if line]
        for event in new:
            self.last[event["pid"]] = event
        self.all.extend(new)
        return new


class Driver:
    """The sweep's driver process (its own session), started again with ``--resume``."""

    def __init__(self, argv: list[str], env: dict[str, str], log: Path) -> None:
        self.argv, self.env, self.log = argv, env, log
        self.process: subprocess.Popen | None = None
        self.starts = 0
        self.started = 0.0  # time.time() of the last start

    def start(self, resume: bool = False) -> None:
        with open(self.log, "a") as log:
            log.write(f"\n==== driver start {self.starts + 1}{' --resume' if resume else ''}\n")
            log.flush()
            self.started = time.time()
            self.process = subprocess.Popen([*self.argv, *(["--resume"] if resume else [])],
                                            cwd=ROOT, env=self.env, stdout=log,
                                            stderr=subprocess.STDOUT, start_new_session=True)
        self.starts += 1

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def tree(self) -> dict[int, Any]:
        """The driver's descendants (its local Ray and the trials' workers) by pid."""
        import psutil

        if not self.alive():
            return {}
        assert self.process is not None
        with contextlib.suppress(psutil.Error):
            return {p.pid: p for p in psutil.Process(self.process.pid).children(recursive=True)}
        return {}

    def kill(self) -> None:
        from tests.servers import stop_process_tree

        if self.process is not None:
            stop_process_tree(self.process, signal.SIGKILL, grace=30)


def kill_and_wait(proc: Any) -> None:
    import psutil

    with contextlib.suppress(psutil.NoSuchProcess):
        proc.kill()
    psutil.wait_procs([proc], timeout=30)


class Injector:
    """Runs a fault plan against a running sweep, one fault after another."""

    def __init__(self, driver: Driver, events: Events, folder: Path, rng: random.Random,
                 server: Any, started: float) -> None:
        self.driver, self.events, self.folder, self.rng = driver, events, folder, rng
        self.server, self.started = server, started
        self.faults: list[Fault] = []
        self._restart: threading.Thread | None = None  # an outage's restart, under way

    def now(self) -> float:
        return time.time() - self.started

    def wait(self, seconds: float) -> bool:
        """Sleeps ``seconds`` while the sweep runs; False if the driver exited meanwhile."""
        deadline = time.time() + seconds
        while time.time() < deadline:
            if not self.driver.alive():
                return False
            time.sleep(0.05)
        return self.driver.alive()

    def running(self, deadline: float) -> bool:
        """Waits until the current driver's trials run (a worker of its tree wrote an event):
        a fault never lands on a driver still starting (which checks the tracking server and
        exits 2 if it is down, as it should)."""
        while time.time() < deadline and self.driver.alive():
            self.events.poll()
            tree = self.driver.tree()
            if any(e["t"] > self.driver.started and e["pid"] in tree for e in self.events.all):
                return True
            time.sleep(0.2)
        return False

    def run(self, kind: str, timeout: float = 300) -> bool:
        """Injects one fault of ``kind``; False if the sweep ended before it could."""
        deadline = time.time() + timeout
        if not self.running(deadline):
            return False
        return {"train": self._phase_kill, "eval": self._phase_kill,
                "checkpoint": self._checkpoint_kill, "driver": self._driver_kill,
                "tracking": self._outage, "driver-in-outage": self._driver_kill_in_outage,
                }[kind](kind, deadline)

    def _mine(self, pid: int) -> Any:
        return self.driver.tree().get(pid)

    def _record_kill(self, kind: str, event: dict[str, Any], proc: Any) -> None:
        kill_and_wait(proc)
        time.sleep(0.2)  # its last event line, if any was being appended
        self.events.poll()
        last = self.events.last.get(event["pid"], event)
        phase = {"tmp-paused": "checkpoint:tmp", "persist-paused": "checkpoint:persist",
                 "report": "report (Ray persisting the checkpoint, sending the result)"}.get(
            last["phase"], last["phase"])
        self.faults.append(Fault(kind, self.now(), phase, last["key"], last["step"]))

    def _phase_kill(self, kind: str, deadline: float) -> bool:
        """SIGKILL a trial while it trains (after a report) or evaluates, at a moment drawn
        within the phase: a fraction of how long this sweep's phases of that kind have lasted
        so far (they take 0.05-0.9 s on an idle 2-core machine, seconds on a busy one)."""
        fraction = self.rng.uniform(0.1, 0.8)
        seen = len(self.events.all)
        while time.time() < deadline and self.driver.alive():
            self.events.poll()
            fresh = [e for e in self.events.all[seen:] if e["phase"] == kind
                     and (kind != "train" or e["step"] > 0)]
            seen = len(self.events.all)
            delay = fraction * self._typical_length(kind)
            for event in fresh:
                proc = self._mine(event["pid"])
                if proc is None or time.time() - event["t"] > delay:
                    continue  # not ours any more, or seen too late to hit this phase
                time.sleep(max(0.0, event["t"] + delay - time.time()))
                self.events.poll()
                if self.events.last.get(event["pid"]) != event:
                    continue  # the phase ended first: wait for another one
                self._record_kill(kind, event, proc)
                if self.faults[-1].hit == kind:
                    return True  # else its phase ended as it was killed: try again
            time.sleep(0.02)
        return False

    def _typical_length(self, phase: str) -> float:
        """The median length of the phases ``phase`` seen so far (0.3 s before the first)."""
        lengths, last = [], {}
        for event in self.events.all:
            before = last.get(event["pid"])
            if before is not None and before["phase"] == phase:
                lengths.append(event["t"] - before["t"])
            last[event["pid"]] = event
        return sorted(lengths)[len(lengths) // 2] if lengths else 0.3

    def _checkpoint_kill(self, kind: str, deadline: float) -> bool:
        where = self.rng.choice(["tmp", "persist"])
        request = self.folder / f"request-{where}"
        request.write_text("")
        try:
            while time.time() < deadline and self.driver.alive():
                self.events.poll()
                paused = [e for e in self.events.last.values() if e["phase"] == f"{where}-paused"
                          and self._mine(e["pid"]) is not None]
                if paused:
                    self._record_kill(kind, paused[0], self._mine(paused[0]["pid"]))
                    return True
                time.sleep(0.05)
            return False
        finally:
            request.unlink(missing_ok=True)

    def _driver_kill(self, kind: str, deadline: float) -> bool:
        """SIGKILL the driver and its Ray a moment after a report of this driver's trials, then
        ``--resume`` (once the tracking server answers: a driver that starts while it does not
        exits 2, as it should, and an operator would wait)."""
        delay = self.rng.uniform(0.0, 4.0)
        mine = set(self.driver.tree())
        while not any(e["phase"] == "reported" and e["pid"] in mine for e in self.events.poll()):
            if not self.wait(0.2) or time.time() > deadline:
                return False
            mine |= set(self.driver.tree())
        if not self.wait(delay):
            return False
        self.driver.kill()
        detail = f"killed, resumed (start {self.driver.starts + 1})"
        time.sleep(self.rng.uniform(0.5, 3.0))
        self.server_back()
        self.faults.append(Fault(kind, self.now(), detail))
        self.driver.start(resume=True)
        return True

    def _outage(self, kind: str, deadline: float) -> bool:
        """The tracking server SIGKILLed and restarted on the same port and stores seconds
        later, in the background: the next faults go on meanwhile."""
        if self.server is None or not self.wait(self.rng.uniform(0.5, 4.0)):
            return False
        self.server_back()
        fault = Fault(kind, self.now(), "")
        self.faults.append(fault)
        self._restart_after(self.rng.uniform(4.0, 10.0), fault)
        return True

    def _driver_kill_in_outage(self, kind: str, deadline: float) -> bool:
        """Both at once (not one of ``KINDS``): the tracking server down, the driver SIGKILLed
        while it holds queued writes, the server back, then ``--resume``."""
        if self.server is None or not self.wait(self.rng.uniform(0.5, 4.0)):
            return False
        self.server_back()
        while not self._driver_sees_server():  # an earlier outage is over for the driver too
            if not self.wait(0.2) or time.time() > deadline:
                return False
        downs = self.driver.log.read_text().count(SERVER_DOWN)
        fault = Fault(kind, self.now(), "")
        self.server.stop(signal.SIGKILL)
        began = time.time()
        queued = True
        while self.driver.log.read_text().count(SERVER_DOWN) == downs:  # until it queues
            if not self.wait(0.2) or time.time() > min(deadline, began + QUEUE_WAIT_S):
                queued = False  # no write came: the sweep is at its end
                break
        if queued and self.wait(self.rng.uniform(1.0, 5.0)):  # more reports queued meanwhile
            self.driver.kill()
            fault.detail = f"driver killed {time.time() - began:.0f} s into the outage"
            self.faults.append(fault)
        self.server.start()
        if fault.detail:
            self.driver.start(resume=True)
        return bool(fault.detail)

    def _driver_sees_server(self) -> bool:
        """Whether the driver has seen every outage it noticed end (its log says so)."""
        text = self.driver.log.read_text()
        return text.count(SERVER_BACK) >= text.count(SERVER_DOWN)

    def _restart_after(self, seconds: float, fault: Fault) -> None:
        def outage() -> None:
            began = time.time()
            time.sleep(seconds)
            self.server.start()
            fault.detail = f"down {time.time() - began:.0f} s"

        self.server.stop(signal.SIGKILL)
        self._restart = threading.Thread(target=outage, daemon=True)
        self._restart.start()

    def server_back(self) -> None:
        """Waits for an outage under way to end (the server restarted and answering)."""
        if self._restart is not None:
            self._restart.join()
            self._restart = None
