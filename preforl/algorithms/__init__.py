"""The algorithms, by name (``TrainConfig.algo``): each is one small object in its own module
that says which negatives it contrasts with and what loss it minimises (``base.Algorithm``).
Adding one is a module here and a line in ``ALGORITHMS``."""

from __future__ import annotations

from preforl.algorithms.base import Algorithm, StepTerms
from preforl.algorithms.bc import Bc
from preforl.algorithms.cpl import Cpl
from preforl.algorithms.preforl import Preforl
from preforl.errors import ConfigError

__all__ = ["ALGORITHMS", "Algorithm", "StepTerms", "get_algorithm"]

ALGORITHMS: dict[str, Algorithm] = {algorithm.name: algorithm for algorithm in (
    Preforl(), Bc(), Cpl())}


def get_algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ConfigError(f"algo must be one of {', '.join(ALGORITHMS)}, got {name!r}")
    return ALGORITHMS[name]
