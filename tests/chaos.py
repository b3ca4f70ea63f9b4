"""Chaos sweeps: a small sweep run while faults are injected at moments drawn from a seed, and
compared with the same sweep run undisturbed.

The undisturbed sweep is ``python sweeps/run.py`` as is (sqlite store). A chaos sweep runs the
same ``sweeps.run.main`` in its own session (``python -c``, with ``chaos_trial`` as the
trainable) against a local Ray, logging to a real ``mlflow server`` on loopback
(``tests/servers.py``). ``chaos_trial`` (``tests/chaos_trial.py``) is
``sweeps.trainable.train_trial`` unchanged, plus an event line (pid, trial, phase, step) appended
to ``events.jsonl`` as each phase begins, so the harness (``tests/chaos_faults.py``) knows what a
process is doing from outside. Fault kinds (``KINDS``), each at a moment drawn from
``random.Random(seed)``:

- ``train``: a trial's worker process SIGKILLed while it trains, after its first report;
- ``eval``: SIGKILL while it evaluates (with ``--eval-workers 0`` the trial plays every
  episode itself: one thread each, two trials at a time on 2 CPUs);
- ``checkpoint``: SIGKILL while the trial writes a checkpoint, at one of two points (drawn):
  between ``Trainer.save``'s tmp write and its ``os.replace`` (``tmp``), or half-way through
  Ray's copy of the checkpoint into its storage (``persist``: half of ``checkpoint.pt`` written).
  These windows last microseconds, so the harness asks for one: the attempt that claims the
  request pauses there (up to ``chaos_trial.PAUSE_S``) until it is killed. That pause is the
  only change to what a trial does, and only for the one attempt that claims it;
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
import math
import os
import random
import shutil
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.chaos_faults import KINDS, Driver, Events, Fault, Injector
from tests.chaos_trial import CHAOS_ENV

ROOT = Path(__file__).resolve().parents[1]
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
        head = [sys.executable, "-c", "import sys; from sweeps.run import main; from tests.chaos_trial "
                "import chaos_trial; sys.exit(main(sys.argv[1:], trainable=chaos_trial))"]
    else:
        run.uri = f"sqlite:///{workdir}/mlflow.db"
        head = [sys.executable, "sweeps/run.py"]
    driver = Driver([*head, *sweep_options(steps), "--storage", str(storage),
                      "--tracking-uri", run.uri, "--experiment", EXPERIMENT], env,
                     workdir / "driver.log")
    started = time.time()
    try:
        driver.start()
        if faults:
            injector = Injector(driver, Events(events_dir / "events.jsonl"), events_dir,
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
