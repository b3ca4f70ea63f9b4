"""The logger protocol the trainer writes to, and the trackers that need no service.

The MLflow adapter lives in ``tracking/`` (mlflow is imported only there).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Protocol

__all__ = ["JsonlLogger", "Logger", "NullLogger"]


class Logger(Protocol):
    def log_params(self, params: dict[str, Any]) -> None: ...

    def log_metrics(self, metrics: dict[str, float], step: int) -> None: ...

    def log_artifact(self, path: str | Path) -> None: ...

    def close(self) -> None: ...


class NullLogger:
    """Drops everything; for tests and library use without tracking."""

    def log_params(self, params: dict[str, Any]) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        pass

    def log_artifact(self, path: str | Path) -> None:
        pass

    def close(self) -> None:
        pass


class JsonlLogger:
    """Appends one JSON line per metrics call to ``path`` (``{"step": n, name: value, ...}``).

    ``resume_from`` drops lines logged after that step, so a resumed run continues the same
    curve without duplicated points, and a last line cut short (the run was killed while
    writing it) is dropped, not a crash of the run that resumes. The kept lines are rewritten
    under a temporary name and renamed, so being killed then loses nothing.
    """

    def __init__(self, path: str | Path, resume_from: int | None = None) -> None:
        self.path = Path(path)
        if resume_from is None:
            self.path.write_text("")
        elif self.path.exists():
            kept = [line for line in self.path.read_text().split("\n")[:-1]  # whole lines
                    if line and json.loads(line)["step"] <= resume_from]
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)
        self._file = self.path.open("a")

    def log_params(self, params: dict[str, Any]) -> None:
        pass  # the run's result.json holds the config

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        self._file.write(json.dumps({"step": step, **metrics}) + "\n")
        self._file.flush()

    def log_artifact(self, path: str | Path) -> None:
        pass

    def close(self) -> None:
        self._file.close()
