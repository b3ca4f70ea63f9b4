"""How a sweep ended, as its exit code: the one place both a grid (``sweeps/run.py``) and a
search (``sweeps/search/tuner.py``) turn Tune's results into 0, 1 or ``INTERRUPTED``.

Tune returns normally after Ctrl-C, and the trials it returns then read as TERMINATED (it
stops them on the way out), so an interrupted sweep is told apart from a finished one by the
state Tune saved just before: there every trial of a finished sweep is TERMINATED (run to its
end, or stopped early by a scheduler such as ASHA) or ERROR, while an interrupted one has
trials saved PENDING or PAUSED, to be run again by ``--resume``. A campaign marks a sweep
finished only when it returns 0 or 1, so a Ctrl-C'd sweep is resumed, not skipped.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

__all__ = ["INTERRUPTED", "saved_statuses", "sweep_exit_code"]

INTERRUPTED = 130  # a sweep stopped before every trial ended (the shell's code for Ctrl-C)


def sweep_exit_code(folder: Path, failed: list[tuple[str, Any]]) -> int:
    """Prints one line per failed trial (``failed``: its name and error) and, when the sweep
    whose Tune experiment is in ``folder`` stopped before all its trials ended, how to continue
    it; returns ``INTERRUPTED`` in that case, else 1 when a trial failed, else 0."""
    for name, error in failed:
        print(f"FAILED {name}: {str(error).strip().splitlines()[-1]}", file=sys.stderr)
    statuses = saved_statuses(folder)
    stopped = sum(status not in ("TERMINATED", "ERROR") for status in statuses)
    if stopped:
        print(f"sweep {folder.name} stopped with {stopped} of {len(statuses)} trials unfinished; "
              f"continue it with --resume", file=sys.stderr)
        return INTERRUPTED
    return 1 if failed else 0


def saved_statuses(folder: Path) -> list[str]:
    """The status of every trial in the experiment state Tune saved in ``folder``."""
    from ray.tune import ExperimentAnalysis

    quiet = logging.getLogger("ray.tune.analysis.experiment_analysis")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # not a warning per trial that never reported
    try:
        return [trial.status for trial in ExperimentAnalysis(str(folder)).trials]
    finally:
        quiet.setLevel(level)
