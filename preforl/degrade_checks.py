"""The valid range of each degradation parameter (``sigma`` of the action-based operator;
``margin``, ``n_neighbors`` and ``nprobe`` of the state-based one), each rule and its message in
one place: ``TrainConfig`` checks its fields with them (raising ``ConfigError``) and
``preforl.degrade`` its arguments (raising ``ValueError``).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

__all__ = ["RangeCheck", "margin_check", "n_neighbors_check", "nprobe_check", "sigma_check"]


class RangeCheck(NamedTuple):
    """Whether a value is in its range, and the message that says the range (and the value)."""

    ok: bool
    message: str

    def require(self, where: str) -> None:
        """Raises ``ValueError("<where>: <message>")`` when the value is out of its range."""
        if not self.ok:
            raise ValueError(f"{where}: {self.message}")


def sigma_check(sigma: Any) -> RangeCheck:
    """Action noise std, a fraction of the action range: finite and > 0."""
    return RangeCheck(sigma > 0 and math.isfinite(sigma),
                      f"sigma must be > 0 and finite (a fraction of the action range, e.g. 0.01), "
                      f"got {sigma!r}")


def margin_check(margin: Any) -> RangeCheck:
    """How much lower a neighbour's score must be, as a fraction of |s|: finite and >= 0."""
    return RangeCheck(math.isfinite(margin) and margin >= 0,
                      f"margin must be >= 0 and finite, got {margin!r}")


def n_neighbors_check(n_neighbors: Any) -> RangeCheck:
    """Neighbours searched per query: an int >= 1."""
    return _count_check("n_neighbors", n_neighbors)


def nprobe_check(nprobe: Any) -> RangeCheck:
    """IVF lists visited per query: an int >= 1."""
    return _count_check("nprobe", nprobe)


def _count_check(name: str, value: Any) -> RangeCheck:
    return RangeCheck(isinstance(value, int) and value >= 1,
                      f"{name} must be an int >= 1, got {value!r}")
