"""Chaos sweeps: a small sweep run while faults are injected at moments drawn from a seed, and
compared with the same sweep run undisturbed.

The undisturbed sweep is ``python sweeps/run.py`` as is (sqlite store). A chaos sweep runs the
same ``sweeps.run.main`` in its own session (``python -c``, with ``chaos_trial`` as the trainable)
against a local Ray, logging to a real ``mlflow server`` on loopback (``tests/servers.py``).
``chaos_trial`` is ``sweeps.trainable.train_trial`` unchanged, plus an event line (pid, trial,
phase, step) appended to ``events.jsonl`` as each phase begins, so the harness knows what a
process is doing from outside. Fault kinds (``KINDS``), each at a moment drawn from
``random.Random(seed)``:

- ``train``: a trial's worker process SIGKILLed while it trains, after its first report;
- ``eval``: SIGKILL while it evaluates (with ``--eval-workers 0`` the trial plays every
  episode itself: one thread each, two trials at a time on 2 CPUs);
- ``checkpoint``: SIGKILL while the trial writes a checkpoint, at one of two points (drawn):
  between ``Trainer.save``'s tmp write and its ``os.replace`` (``tmp``), or half-way through
  Ray's copy of the checkpoint into its storage (``persist``: half of ``checkpoint.pt`` written).
  These windows last microseconds, so the harness asks for one: the attempt that claims the
  request pauses there (up to ``PAUSE_S``) until it is killed. That pause is the only change to
  what a trial does, and only for the one attempt that claims it;
- ``driver``: the driver and its local Ray SIGKILLed (every process of its session and tree),
  then ``--resume`` (once the tracking server answers);
- ``tracking``: the tracking server SIGKILLed, restarted on the same port and stores seconds
  later, while the trials go on and the next faults are injected;
- ``driver-in-outage`` (not one of ``KINDS``, the slow tests use it): the driver SIGKILLed while
  the server is down and it holds queued writes, then the server back and ``--resume``.

A worker is killed only while its last event is the wanted phase, and each kill is counted under
the phase its process was in when it died (its last event), so the figures say what happened.
Only processes of the sweep's own driver tree are killed (checked by pid ancestry); other Ray
instances on the machine are left alone. Ray's temp folder (``RAY_TMPDIR``) and the trials' temp
folders (``TMPDIR``) are the sweep's own, so what a killed process leaves there is found.

``compare`` states what "identical" means: every trial of the undisturbed sweep has exactly one
child run under the sweep's one parent run, FINISHED; the same params; for every metric key the
same points, ``(step, value)`` in step order, with no step twice (a retry's replayed point is a
duplicate, not "the same"), so the final ``eval/score`` too; and the final checkpoint (the
``checkpoint/`` artifact) equal entry by entry: every tensor ``torch.equal`` (policy, optimizer,
RNG states), every other value ``==``. ``leftovers`` lists partial files a later run could trip
over.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CHAOS_ENV = "PREFORL_CHAOS_DIR"  # set only for a chaos sweep's driver (inherited by its workers)
KINDS = ("train", "eval", "checkpoint", "driver", "tracking")
PAUSE_S = 90.0  # how long a trial that claimed a checkpoint request waits to be killed
QUEUE_WAIT_S = 60.0  # how long a driver-in-outage fault waits for the driver to queue a write
EVAL_EVERY = 200
SHORT_STEPS, LONG_STEPS = 400, 800  # the short form's trials and the long form's (room for 6 faults)


def sweep_options(steps: int) -> list[str]:
    """1 task x {preforl, bc} x 3 seeds = 6 trials, fp32 on CPU, evaluated every EVAL_EVERY."""
    return ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick",
            "--algos", "preforl,bc", "--seeds", "3", "--set", "precision=fp32",
            "--set", f"steps={steps}", f"eval_every={EVAL_EVERY}", "log_every=50",
            "hidden=16,16", "batch_size=8", "k=20", "window=40",
            "--eval-episodes", "2", "--num-cpus", "2", "--eval-workers", "0",
            "--max-failures", "20"]


TRIALS = [f"metaworld-button-press-{algo}-seed{seed}" for algo in ("preforl", "bc")
          for seed in range(3)]
EXPERIMENT = "chaos"


# -- in the trial's worker: phase events and the checkpoint pauses --------------------------------
_STATE: dict[str, Any] = {}


def chaos_trial(trial: dict[str, Any]) -> None:
    """``train_trial``, with phase events (and a requested checkpoint pause) in a chaos sweep."""
    from sweeps.trainable import train_trial

    folder = os.environ.get(CHAOS_ENV)
    if folder:
        _install_hooks(Path(folder), trial["spec"]["key"])
    train_trial(trial)


def _event(phase: str, step: int | None = None) -> None:
    if step is not None:
        _STATE["step"] = step
    line = json.dumps({"t": time.time(), "pid": os.getpid(), "key": _STATE["key"],
                       "phase": phase, "step": _STATE.get("step", 0)}) + "\n"
    fd = os.open(_STATE["folder"] / "events.jsonl", os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    try:
        os.write(fd, line.encode())  # one small append: whole lines, whoever writes
    finally:
        os.close(fd)


def _claim(where: str) -> bool:
    """True for the one process that takes the harness's request to pause at ``where``."""
    folder = _STATE["folder"]
    try:
        os.rename(folder / f"request-{where}", folder / f"claimed-{where}-{os.getpid()}")
        return True
    except FileNotFoundError:
        return False


def _pause(where: str) -> None:
    _event(f"{where}-paused")
    time.sleep(PAUSE_S)  # killed here; if not, go on as if nothing happened
    _event(f"{where}-resumed")


class _PausingOs:
    """``os`` for ``preforl.trainer``: ``replace`` (the second half of ``Trainer.save``) pauses
    first when this process claims the ``tmp`` request."""

    def __getattr__(self, name: str) -> Any:
        return getattr(os, name)

    def replace(self, src: Any, dst: Any) -> None:
        if _claim("tmp"):
            _pause("tmp")
        os.replace(src, dst)


def _install_hooks(folder: Path, key: str) -> None:
    _STATE.update(folder=folder, key=key, step=0)
    if _STATE.get("installed"):
        _event("start")
        return
    from ray import tune
    from ray.train._internal import storage

    import preforl.trainer as trainer_module
    from preforl.trainer import Trainer

    fit, run_evaluation, report = Trainer.fit, Trainer.run_evaluation, tune.report
    copy_files = storage._pyarrow_fs_copy_files

    def fit_with_event(self: Trainer, **kwargs: Any) -> Any:
        _event("train", self.step)
        return fit(self, **kwargs)

    def run_evaluation_with_event(self: Trainer, evaluate: Any) -> Any:
        _event("eval", self.step)
        return run_evaluation(self, evaluate)

    def report_with_event(metrics: dict[str, Any], **kwargs: Any) -> None:
        _event("report", int(metrics.get("step", 0)))
        report(metrics, **kwargs)
        _event("reported")

    def copy_with_pause(source: str, destination: str, **kwargs: Any) -> Any:
        checkpoint = Path(source) / "checkpoint.pt"
        if checkpoint.is_file() and _claim("persist"):
            target = Path(destination) / checkpoint.name
            target.parent.mkdir(parents=True, exist_ok=True)
            data = checkpoint.read_bytes()
            with open(target, "wb") as file:  # the copy, stopped half-way
                file.write(data[: len(data) // 2])
            _pause("persist")
        return copy_files(source, destination, **kwargs)

    Trainer.fit = fit_with_event  # type: ignore[method-assign]
    Trainer.run_evaluation = run_evaluation_with_event  # type: ignore[method-assign]
    tune.report = report_with_event
    storage._pyarrow_fs_copy_files = copy_with_pause
    trainer_module.os = _PausingOs()  # type: ignore[assignment]
    _STATE["installed"] = True
    _event("start")


# -- the harness's side --------------------------------------------------------------------------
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


@dataclass
class SweepRun:
    """A sweep that ran to the end: where its record is, and what was done to it."""

    uri: str
    storage: Path
    datasets: Path
    temp: Path
    seconds: float
    driver_starts: int = 1
    faults: list[Fault] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)  # kinds planned but not injected
    output: str = ""
    server: Any = None  # a chaos sweep's tracking server

    def close(self) -> None:
        """Stops the tracking server and removes the temp folder."""
        if self.server is not None:
            self.server.stop()
            self.server = None
        shutil.rmtree(self.temp, ignore_errors=True)

    def counts(self) -> Counter:
        return Counter(f.hit for f in self.faults)


class _Events:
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


class _Driver:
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


def _kill_and_wait(proc: Any) -> None:
    import psutil

    with contextlib.suppress(psutil.NoSuchProcess):
        proc.kill()
    psutil.wait_procs([proc], timeout=30)


class _Injector:
    """Runs a fault plan against a running sweep, one fault after another."""

    def __init__(self, driver: _Driver, events: _Events, folder: Path, rng: random.Random,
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
        _kill_and_wait(proc)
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
        downs = self.driver.log.read_text().count(_SERVER_DOWN)
        fault = Fault(kind, self.now(), "")
        self.server.stop(signal.SIGKILL)
        began = time.time()
        queued = True
        while self.driver.log.read_text().count(_SERVER_DOWN) == downs:  # until it queues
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
        return text.count(_SERVER_BACK) >= text.count(_SERVER_DOWN)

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


_SERVER_DOWN = "does not answer; queueing writes"  # tracking/outbox.py's warnings
_SERVER_BACK = "the queued writes are logged"


def run_sweep(workdir: Path, datasets: Path, *, faults: list[str] | tuple[str, ...] = (),
              seed: int = 0, steps: int = SHORT_STEPS, timeout: float = 1200) -> SweepRun:
    """Runs the sweep (``sweep_options(steps)``) in ``workdir`` to its end: with ``faults``
    (kinds, injected in this order) a chaos sweep logging to an ``mlflow server`` (left
    running for ``compare``: ``close()`` stops it), without them plain ``sweeps/run.py`` on a
    sqlite store."""
    from tests.servers import MlflowServer

    workdir.mkdir(parents=True, exist_ok=True)
    temp = Path(tempfile.mkdtemp(prefix="chaos-", dir="/tmp"))  # Ray's socket paths stay short
    (temp / "tmp").mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", CHAOS_ENV)}
    env.update(MINARI_DATASETS_PATH=str(datasets), PYTHONPATH=str(ROOT), RAY_TMPDIR=str(temp),
               TMPDIR=str(temp / "tmp"))
    storage = workdir / "ray"
    run = SweepRun("", storage / EXPERIMENT, datasets, temp, 0.0)
    if faults:
        run.server = MlflowServer(workdir / "mlflow").start()
        run.uri = run.server.uri
        events_dir = workdir / "chaos"
        events_dir.mkdir()
        env[CHAOS_ENV] = str(events_dir)
        head = [sys.executable, "-c", "import sys; from sweeps.run import main; from tests.chaos "
                "import chaos_trial; sys.exit(main(sys.argv[1:], trainable=chaos_trial))"]
    else:
        run.uri = f"sqlite:///{workdir}/mlflow.db"
        head = [sys.executable, "sweeps/run.py"]
    driver = _Driver([*head, *sweep_options(steps), "--storage", str(storage),
                      "--tracking-uri", run.uri, "--experiment", EXPERIMENT], env,
                     workdir / "driver.log")
    started = time.time()
    try:
        driver.start()
        if faults:
            injector = _Injector(driver, _Events(events_dir / "events.jsonl"), events_dir,
                                 random.Random(seed), run.server, started)
            try:
                for kind in faults:
                    if not injector.run(kind):
                        run.missed.append(kind)
            finally:
                injector.server_back()
            run.faults = injector.faults
        assert driver.process is not None
        driver.process.wait(timeout=max(1.0, timeout - (time.time() - started)))
        run.seconds = time.time() - started
        run.driver_starts = driver.starts
        run.output = driver.log.read_text()
        if driver.process.returncode != 0:
            raise AssertionError(f"the sweep's driver exited {driver.process.returncode}:\n"
                                 f"{run.output[-6000:]}")
        return run
    except BaseException:
        run.close()
        raise
    finally:
        driver.kill()


# -- the record --------------------------------------------------------------------------------
@dataclass
class Comparison:
    lost: list[str] = field(default_factory=list)  # trials without a run
    duplicated: list[str] = field(default_factory=list)  # trials with more than one run
    unfinished: list[str] = field(default_factory=list)  # runs not FINISHED
    metric_mismatches: list[str] = field(default_factory=list)
    param_mismatches: list[str] = field(default_factory=list)
    checkpoint_mismatches: list[str] = field(default_factory=list)
    points: int = 0  # metric points compared

    @property
    def ok(self) -> bool:
        return not (self.lost or self.duplicated or self.unfinished or self.metric_mismatches
                    or self.param_mismatches or self.checkpoint_mismatches)

    def summary(self) -> str:
        return (f"runs lost {len(self.lost)}, duplicated {len(self.duplicated)}, not FINISHED "
                f"{len(self.unfinished)}, metric mismatches {len(self.metric_mismatches)} (of "
                f"{self.points} points), param mismatches {len(self.param_mismatches)}, "
                f"checkpoint mismatches {len(self.checkpoint_mismatches)}")

    def details(self) -> str:
        return "\n".join(f"{name}: {value}" for name, value in self.__dict__.items()
                         if isinstance(value, list) and value)


@dataclass
class _Record:
    """One sweep's MLflow record, by trial key."""

    runs: dict[str, list[Any]]
    histories: dict[str, dict[str, list[tuple[int, float]]]]
    params: dict[str, dict[str, str]]
    inputs: dict[str, list[tuple[str, str]]]  # the datasets logged as inputs (name, digest)
    checkpoints: dict[str, dict[str, Any]]
    parent_status: str


def read_record(uri: str, folder: Path) -> _Record:
    from mlflow import MlflowClient

    from preforl.trainer import read_checkpoint

    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    assert experiment is not None, f"no experiment {EXPERIMENT!r} at {uri}"
    runs = client.search_runs([experiment.experiment_id], max_results=1000)
    parents = [r for r in runs if "sweep" in r.data.tags]
    assert len(parents) == 1, f"{len(parents)} parent runs"
    by_key: dict[str, list[Any]] = {}
    for run in runs:
        if "trial_key" in run.data.tags:
            assert run.data.tags["mlflow.parentRunId"] == parents[0].info.run_id
            by_key.setdefault(run.data.tags["trial_key"], []).append(run)
    histories, params, inputs, checkpoints = {}, {}, {}, {}
    for key, found in by_key.items():
        run = found[0]
        inputs[key] = sorted((i.dataset.name, i.dataset.digest) for i in run.inputs.dataset_inputs)
        histories[key] = {
            name: [(m.step, m.value) for m in sorted(client.get_metric_history(run.info.run_id,
                                                                                 name),
                                                      key=lambda m: (m.step, m.timestamp))]
            for name in run.data.metrics}
        params[key] = dict(run.data.params)
        target = folder / key
        target.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(Exception):
            path = client.download_artifacts(run.info.run_id, "checkpoint/checkpoint.pt",
                                             str(target))
            checkpoints[key] = read_checkpoint(path)
    return _Record(by_key, histories, params, inputs, checkpoints, parents[0].info.status)


def _same(a: Any, b: Any) -> bool:
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)
                and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


def compare(baseline: SweepRun, chaos: SweepRun, folder: Path) -> Comparison:
    """The chaos sweep's MLflow record against the undisturbed one's (module docstring)."""
    want = read_record(baseline.uri, folder / "baseline")
    got = read_record(chaos.uri, folder / "chaos")
    result = Comparison()
    for key in sorted(want.runs):
        runs = got.runs.get(key, [])
        if not runs:
            result.lost.append(key)
            continue
        if len(runs) > 1:
            result.duplicated.append(f"{key}: {len(runs)} runs")
        if runs[0].info.status != "FINISHED":
            result.unfinished.append(f"{key}: {runs[0].info.status}")
        for name in sorted(set(want.histories[key]) | set(got.histories[key])):
            expected = want.histories[key].get(name, [])
            actual = got.histories[key].get(name, [])
            result.points += len(expected)
            twice = {which: sorted(s for s, n in Counter(s for s, _ in points).items() if n > 1)
                     for which, points in (("chaos", actual), ("undisturbed", expected))}
            if twice["chaos"] or twice["undisturbed"]:
                result.metric_mismatches.append(f"{key} {name}: steps logged twice {twice}")
            elif actual != expected:
                result.metric_mismatches.append(f"{key} {name}: {actual} != {expected}")
        if got.params[key] != want.params[key]:
            result.param_mismatches.append(
                f"{key}: {sorted(set(got.params[key].items()) ^ set(want.params[key].items()))}")
        if got.inputs[key] != want.inputs[key]:
            result.param_mismatches.append(f"{key} inputs: {got.inputs[key]} != "
                                           f"{want.inputs[key]}")
        if key not in got.checkpoints or key not in want.checkpoints:
            result.checkpoint_mismatches.append(f"{key}: no checkpoint artifact")
        elif not _same(got.checkpoints[key], want.checkpoints[key]):
            differ = [k for k in want.checkpoints[key]
                      if not _same(got.checkpoints[key].get(k), want.checkpoints[key][k])]
            result.checkpoint_mismatches.append(f"{key}: entries differ: {differ}")
    result.lost.extend(f"(extra run) {key}" for key in got.runs if key not in want.runs)
    if got.parent_status != "FINISHED":
        result.unfinished.append(f"the sweep's parent run: {got.parent_status}")
    return result


def leftovers(run: SweepRun) -> list[str]:
    """What killed processes left: temp files in the Ray storage and checkpoints there that do
    not load, temp datasets and unfinished demo stashes in the datasets folder, files in the
    sweep's processes' temp folder (``TMPDIR``: e.g. a checkpoint a killed trial wrote there
    for Ray to copy)."""
    from preforl.errors import PreforlError
    from preforl.trainer import read_checkpoint

    found = [f"storage: {p}" for p in run.storage.rglob("*.tmp")]
    for checkpoint in sorted(run.storage.glob("*/checkpoint_*")):
        path = checkpoint / "checkpoint.pt"
        try:
            read_checkpoint(path)
        except (OSError, RuntimeError, PreforlError, EOFError) as error:
            found.append(f"storage: {path} does not load ({type(error).__name__})")
    found += [f"datasets: {p}" for p in run.datasets.glob(".preforl-tmp-*")]
    found += [f"datasets: {p}" for p in run.datasets.glob(".preforl-partial/**/*") if p.is_file()]
    found += [f"temp: {p}" for p in sorted((run.temp / "tmp").rglob("*")) if p.is_file()]
    return found


def figures(baseline: SweepRun, runs: list[tuple[SweepRun, Comparison]]) -> str:
    """The chaos figures: sweeps, faults by kind, runs lost and duplicated, mismatches, time."""
    faults = Counter()
    for run, _ in runs:
        faults.update(run.counts())
    lines = [f"undisturbed sweep: {baseline.seconds:.0f} s",
             f"chaos sweeps: {len(runs)}; faults injected by kind: "
             + ", ".join(f"{k} {faults.get(k, 0)}" for k in
                         [*KINDS, *sorted(set(faults) - set(KINDS))]),
             ]
    for number, (run, result) in enumerate(runs, 1):
        lines.append(f"  sweep {number}: {run.seconds:.0f} s ({run.seconds - baseline.seconds:+.0f} s"
                     f" against undisturbed), {run.driver_starts} driver starts; "
                     f"{result.summary()}")
        lines += [f"    {f.at:6.1f} s {f.kind}: {f.detail} {f.trial} step {f.step}"
                  for f in run.faults]
        if run.missed:
            lines.append(f"    not injected (the sweep ended first): {run.missed}")
    return "\n".join(lines)
