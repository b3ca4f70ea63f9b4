"""The chaos sweep's trainable, in its trial workers: ``chaos_trial`` is
``sweeps.trainable.train_trial`` unchanged, plus an event line (pid, trial, phase, step) appended
to ``events.jsonl`` as each phase begins (so the harness, ``tests/chaos_faults.py``, knows from
outside what a process is doing) and, for the one attempt that claims the harness's request, a
pause inside a checkpoint write (between ``Trainer.save``'s tmp write and its ``os.replace``,
or half-way through Ray's copy of ``checkpoint.pt``) until it is killed. The hooks are installed
only when ``CHAOS_ENV`` names the events folder (a chaos sweep's driver sets it)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

CHAOS_ENV = "PREFORL_CHAOS_DIR"  # set only for a chaos sweep's driver (inherited by its workers)
PAUSE_S = 90.0  # how long a trial that claimed a checkpoint request waits to be killed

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
