"""What a sweep's terminal shows while Tune runs its trials (unless ``--verbose``): a line per
trial when its status, step or score changed (``LiveView``), and the project's own warnings.

Everything else the driver prints meanwhile goes to the sweep's ``driver.log``
(``driver_log``): Tune's trial table (hundreds of copies in a long sweep), its per-result
dumps ("Result for ..." with the whole training history), its and Ray's log lines with the
tracebacks of failed trials, and the output of a cluster's workers that Ray sends to the
driver (a local Ray keeps its workers' output in its own log files: ``sweeps/preflight.py``
``start_ray``). A failed trial still reaches the terminal: its live line says FAILED with the
error's last line, and the sweep ends with a FAILED line per trial (``sweeps/outcome.py``).
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from ray import tune

from sweeps.describe import table_parameters
from sweeps.estimate import hours_text
from sweeps.mlflow_callback import error_text
from sweeps.space import TrialSpec
from tracking import schema

__all__ = ["LIVE_INTERVAL_S", "LiveView", "driver_log"]

LIVE_INTERVAL_S = 30.0  # the live view prints what changed at most this often
# the terminal while ``driver_log`` sends the process's output to the log (none: not sent)
_TERMINAL: list[TextIO] = []
_PROJECT_LOGGERS = ("preforl", "sweeps", "tracking")
_ENDED = ("TERMINATED", "ERROR")


@contextlib.contextmanager
def driver_log(path: Path, header: str) -> Iterator[None]:
    """Appends this process's stdout and stderr to ``path`` (after ``header``) while in the
    block, and the log lines of Ray's handlers and of those that write there (a handler holds
    the stream it was made with); the live view and the project's warnings (a tracking
    server that does not answer, ``tracking/outbox.py``) still go to the terminal."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", buffering=1) as log:
        log.write(header)
        out, err = sys.stdout, sys.stderr
        known = dict(logging.Logger.manager.loggerDict)  # a copy: threads add to it
        loggers = {"": logging.getLogger(), **{name: lg for name, lg in known.items()
                                              if isinstance(lg, logging.Logger)}}
        # a handler can sit on several loggers (pytest's on every non-propagating one): each
        # is moved once, or the second move would take the log for the stream to give back
        handlers = {id(handler): handler for logger in loggers.values()
                    for handler in logger.handlers if isinstance(handler, logging.StreamHandler)
                    and _writes_to_terminal(handler, (out, err))}
        moved = [(handler, handler.setStream(log)) for handler in handlers.values()]
        warnings = logging.StreamHandler(err)
        warnings.setLevel(logging.WARNING)
        ours = [logging.getLogger(name) for name in _PROJECT_LOGGERS]
        for logger in ours:
            logger.addHandler(warnings)
        _TERMINAL.append(out)
        sys.stdout = sys.stderr = log
        try:
            yield
        finally:
            sys.stdout, sys.stderr = out, err
            _TERMINAL.pop()
            for logger in ours:
                logger.removeHandler(warnings)
            for handler, stream in reversed(moved):
                handler.setStream(stream)


def _writes_to_terminal(handler: logging.StreamHandler, terminal: tuple[TextIO, TextIO]) -> bool:
    """Whether ``driver_log`` sends ``handler``'s lines to the log: it writes to this process's
    stdout or stderr, or it is Ray's own (made at import with the stderr of then). Other
    handlers on Ray's loggers keep their streams (pytest puts its own on every logger that does
    not propagate), so do lines kept in memory (a ``StringIO``: a test's or a notebook's
    capture), and a closed stream (an earlier capture's) takes no lines and cannot be flushed."""
    stream = handler.stream
    if isinstance(stream, io.StringIO) or getattr(stream, "closed", False):
        return False
    return stream in terminal or type(handler).__module__.partition(".")[0] == "ray"


class LiveView(tune.Callback):
    """The sweep's live view: under a header printed once, a line per trial whose row changed
    (its status, step, score, pair weight), at most every ``interval`` seconds and when the
    sweep ends. A line reads: time since the sweep started, trials ended of all, what tells
    the trial apart (task, algo, swept values, seed), its status, step of its steps, last
    ``eval/score`` and ``train/pair_weight``, and the time it has left at its pace so far.
    It prints only while ``driver_log`` holds the terminal: with ``--verbose``, Tune's own
    table is the view. Tune pickles it with the sweep, and ``--resume`` restores that one
    (what it had printed is not kept); a sweep started before it existed has none."""

    def __init__(self, trials: list[TrialSpec], steps: dict[str, int],
                 interval: float = LIVE_INTERVAL_S) -> None:
        """``steps``: each trial's training steps, by trial key."""
        parameters = table_parameters(trials)
        self.fixed = {t.key: [str(_at(t.as_dict(), path)) for path in parameters]
                      for t in trials}
        self.steps = steps
        self.interval = interval
        most = max(steps.values(), default=0)
        values = [("elapsed", "0:00:00"), ("ended", f"{len(trials)}/{len(trials)}"),
                  *((name, max((row[i] for row in self.fixed.values()), key=len, default=""))
                    for i, name in enumerate(parameters.values())),
                  ("status", "TERMINATED"), ("step", f"{most}/{most}"), ("score", "100.0"),
                  ("pair weight", "0.00"), ("left", "~59 min")]
        self.columns = [(name, max(len(name), len(widest))) for name, widest in values]
        self._reset()

    def _reset(self) -> None:
        self._started = time.monotonic()
        self._last = -float("inf")  # when it last printed
        self._printed: dict[str, list[str]] = {}  # trial key -> its row as last printed
        self._changed: dict[str, Any] = {}  # trial key -> the trial, changed since
        self._notes: dict[str, str] = {}  # trial key -> what its line adds (a failure)
        self._trials: list = []  # every trial of the sweep, as Tune last passed them
        self._header = False

    def __getstate__(self) -> dict[str, Any]:  # Tune pickles callbacks with the experiment
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reset()

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._change(trials, trial)

    def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict,
                        **info: Any) -> None:
        self._change(trials, trial)

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._change(trials, trial)

    def on_trial_recover(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._change(trials, trial, f"failed, retried: {_last_line(error_text(trial))}")

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._change(trials, trial, f"FAILED: {_last_line(error_text(trial))}")

    def on_step_end(self, iteration: int, trials: list, **info: Any) -> None:
        if time.monotonic() - self._last >= self.interval:
            self._print()

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        self._print()

    def _change(self, trials: list, trial: Any, note: str = "") -> None:
        key = trial.config["spec"]["key"]
        if key in self.fixed:  # another is left out: a callback that raised would stop Tune
            self._trials = trials
            self._changed[key] = trial
            self._notes[key] = note

    def _print(self) -> None:
        """The rows that changed since they were last printed, to the terminal."""
        if not _TERMINAL:
            return
        elapsed = _clock(time.monotonic() - self._started)
        ended = f"{sum(t.status in _ENDED for t in self._trials)}/{len(self.fixed)}"
        lines = []
        for key, trial in self._changed.items():
            row = [*self.fixed[key], *self._state(key, trial)]
            if row != self._printed.get(key):
                self._printed[key] = row
                lines.append(self._line([elapsed, ended, *row]))
        self._changed.clear()
        if not lines:
            return
        if not self._header:
            lines.insert(0, self._line([name for name, _ in self.columns]))
            self._header = True
        print("\n".join(lines), file=_TERMINAL[-1], flush=True)
        self._last = time.monotonic()

    def _state(self, key: str, trial: Any) -> list[str]:
        """The trial's status, step, score, pair weight and time left, and its note."""
        result = trial.last_result or {}
        step, steps = result.get("step"), self.steps.get(key, 0)
        score, weight = result.get(schema.SCORE), result.get("train/pair_weight")
        status = trial.status
        left = "-"
        if status == "RUNNING" and step and steps > step:  # at its pace so far
            left = "~" + hours_text(float(result.get("time_total_s", 0.0)) / step * (steps - step))
        return [status, "-" if step is None else f"{step}/{steps}",
                "-" if score is None else f"{score:.1f}",
                "-" if weight is None else f"{weight:.2f}", left, self._notes.get(key, "")]

    def _line(self, cells: list[str]) -> str:
        widths = [width for _, width in self.columns]
        text = "  ".join(cell.ljust(width) for cell, width in zip(cells, widths, strict=False))
        return (text + "  " + "  ".join(cells[len(widths):])).rstrip()


def _at(spec: dict[str, Any], path: str) -> Any:
    """The value at a trial table column's config path (``spec/task``, ``spec/swept/NAME``);
    "-" where the trial has none (an algo without that grid name: the grid's baseline)."""
    value: Any = {"spec": spec}
    for part in path.split("/"):
        if part not in value:
            return "-"
        value = value[part]
    return value


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "trial failed"
