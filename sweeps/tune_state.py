"""What a grid sweep's ``--resume`` reads of Tune's saved state (``experiment_state-*.json``).

Tune starts a sweep's pending trials in the order it added them. A new sweep adds them in the
plan's order (``sweeps/space.py``: task by task, seed by seed, every algo and grid value of a
seed side by side). A restored one adds them in the order of the state file, which Tune writes
from a set: an arbitrary order, so a restored sweep stopped again could leave one algo's seeds
done and the other's not started. Before a restore the state's trials are put back in the
plan's order.

Ray's memory monitor kills a trial's process when the node runs short of memory, and Tune
(2.5x) lets that ``OutOfMemoryError`` out of ``tuner.fit()`` instead of failing the one trial:
``fit_through_memory_kills`` resumes the sweep from the saved state then, as ``--resume`` would.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["fit_through_memory_kills", "killed_for_memory", "put_trials_in_plan_order",
           "tune_state_saved"]

STATE_FILES = "experiment_state-*.json"


def tune_state_saved(folder: Path) -> bool:
    """Whether Tune saved a sweep's state in ``folder`` (``experiment_state-*.json``, written at
    its first step). A driver killed before that leaves ``tuner.pkl`` alone, which Tune cannot
    restore (it keeps no search space there: the restored trials have no config), so
    ``--resume`` starts such a sweep anew in the same folder; MLflow finds its runs again."""
    return any(folder.glob(STATE_FILES))


def put_trials_in_plan_order(folder: Path, keys: list[str]) -> None:
    """Sorts the trials of every Tune state file in ``folder`` by the position of their trial
    key in ``keys`` (trials whose key is not there keep their order, after the others); the
    rest of each file is kept as it is. A file already in that order is not written; a file
    whose layout this does not know is left alone (the sweep then resumes in Tune's order)."""
    position = {key: i for i, key in enumerate(keys)}

    def rank(entry: list[str]) -> int:
        return position.get(json.loads(entry[0])["config"]["spec"]["key"], len(keys))

    for path in sorted(folder.glob(STATE_FILES)):
        try:
            state = json.loads(path.read_text())
            trials = state["trial_data"]
            ordered = sorted(trials, key=rank)
        except (ValueError, KeyError, TypeError, IndexError):
            continue
        if ordered != trials:
            state["trial_data"] = ordered
            scratch = path.with_name(path.name + ".reordered")
            scratch.write_text(json.dumps(state))
            os.replace(scratch, path)


def killed_for_memory(error: BaseException) -> bool:
    """Whether ``error``, or an error it was raised from, is Ray's ``OutOfMemoryError`` (its
    memory monitor killed a worker)."""
    from ray.exceptions import OutOfMemoryError

    seen: BaseException | None = error
    while seen is not None:
        if isinstance(seen, OutOfMemoryError):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def fit_through_memory_kills(tuner: Any, restore: Callable[[], Any], folder: Path,
                             max_failures: int) -> tuple[Any, bool]:
    """``tuner.fit()``'s results, and whether they came from a restored tuner: a fit that a
    memory kill ends is resumed from the state Tune saved in ``folder`` (``restore()`` gives the
    restored tuner), the killed trial starting again from its last checkpoint, at most
    ``max(max_failures, 1)`` times (``--max-failures``). Any other error, a kill before Tune
    saved its state and the kill after the last retry end the sweep (``--resume`` continues
    it)."""
    retries = max(max_failures, 1)
    restored, retry = False, 0
    while True:
        try:
            return tuner.fit(), restored
        except Exception as error:
            if retry == retries or not killed_for_memory(error) or not tune_state_saved(folder):
                raise
        retry += 1
        print(f"Ray's memory monitor killed a trial's process (the node ran short of memory): "
              f"resuming the sweep from its saved state (retry {retry} of {retries}); if it "
              f"recurs, run fewer trials at a time (a larger --cpus-per-trial) or free memory",
              file=sys.stderr, flush=True)
        tuner, restored = restore(), True
