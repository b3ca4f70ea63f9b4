"""What a grid sweep's ``--resume`` reads of Tune's saved state (``experiment_state-*.json``).

Tune starts a sweep's pending trials in the order it added them. A new sweep adds them in the
plan's order (``sweeps/space.py``: task by task, seed by seed, every algo and grid value of a
seed side by side). A restored one adds them in the order of the state file, which Tune writes
from a set: an arbitrary order, so a restored sweep stopped again could leave one algo's seeds
done and the other's not started. Before a restore the state's trials are put back in the
plan's order.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["put_trials_in_plan_order", "tune_state_saved"]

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
