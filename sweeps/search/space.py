"""A search's space: ``--space NAME=DIST`` items parsed into ``Dist`` objects.

    uniform:LO:HI      a float, uniform in [LO, HI]
    loguniform:LO:HI   a float, uniform in log space (0 < LO)
    int:LO:HI          an integer in [LO, HI], both included
    choice:A,B,C       one of the values (``hidden`` separates settings with ``;``:
                       ``hidden=choice:256,256;1024,1024``)

Names and syntax are checked here; whether the values make a valid config is checked by
``sweeps/search/plan.py``'s ``plan_search`` (with each ``Dist``'s ``probes``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from preforl.config import TrainConfig, field_names, parse_value
from preforl.errors import ConfigError

__all__ = ["KINDS", "Dist", "coerce", "parse_space"]

KINDS = ("uniform", "loguniform", "int", "choice")


@dataclass(frozen=True)
class Dist:
    """One searched hyperparameter's distribution; ``choices`` holds the values' text."""

    name: str
    kind: str
    low: float = 0.0
    high: float = 0.0
    choices: tuple[str, ...] = ()

    @property
    def text(self) -> str:
        if self.kind == "choice":
            return f"{self.name}=choice:{(';' if self.name == 'hidden' else ',').join(self.choices)}"
        return f"{self.name}={self.kind}:{_number(self.low)}:{_number(self.high)}"

    def probes(self) -> list[Any]:
        """Values that must all make a valid config: the bounds and the middle, or every
        choice."""
        if self.kind == "choice":
            return list(self.choices)
        if self.kind == "int":
            return [int(self.low), int(self.high), int((self.low + self.high) // 2)]
        middle = (math.sqrt(self.low * self.high) if self.kind == "loguniform"
                  else (self.low + self.high) / 2)
        return [self.low, self.high, middle]

    def contains(self, value: Any) -> bool:
        """Whether a value in the searcher's form (a number, or a choice's text) is in it."""
        if self.kind == "choice":
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        if self.kind == "int" and not float(value).is_integer():
            return False
        return self.low <= value <= self.high

    def point(self, typed: Any) -> Any:
        """A typed config value in the searcher's form (a choice's text), or None outside."""
        if self.kind == "choice":
            return next((c for c in self.choices if parse_value(self.name, c) == typed), None)
        if isinstance(typed, bool) or not isinstance(typed, int | float):
            return None
        value = int(typed) if self.kind == "int" else float(typed)
        return value if self.contains(value) else None


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() and abs(value) < 1e15 else repr(value)


def parse_space(items: list[str]) -> dict[str, Dist]:
    """``--space NAME=DIST`` items -> {name: Dist}; names and syntax checked here, values
    against the config in ``plan_search``."""
    space: dict[str, Dist] = {}
    valid = field_names()
    for item in items:
        name, sep, spec = item.partition("=")
        name = name.strip()
        kind, colon, rest = spec.partition(":")
        kind = kind.strip()
        usage = (f"--space {item}: expected NAME=uniform:LO:HI, loguniform:LO:HI, int:LO:HI or "
                 f"choice:A,B,...")
        if not sep or not name or not colon or not rest:
            raise ConfigError(usage)
        if name not in valid:
            raise ConfigError(f"--space {item}: unknown hyperparameter {name}; valid names: "
                              f"{', '.join(valid)}")
        if name in space:
            raise ConfigError(f"--space {item}: {name} is given twice")
        default = getattr(TrainConfig(), name)
        if kind == "choice":
            choices = tuple(c.strip() for c in rest.split(";" if name == "hidden" else ","))
            if len(choices) < 2 or not all(choices):
                raise ConfigError(f"--space {item}: choice needs two or more values, e.g. "
                                  f"{name}=choice:A,B")
            typed = [parse_value(name, c) for c in choices]  # a ConfigError names the value
            if len(set(typed)) < len(typed):
                raise ConfigError(f"--space {item}: a value is listed twice")
            space[name] = Dist(name, kind, choices=choices)
            continue
        if kind not in KINDS:
            raise ConfigError(f"--space {item}: unknown distribution {kind!r}; valid: "
                              f"{', '.join(KINDS)}")
        bounds = rest.split(":")
        if len(bounds) != 2:
            raise ConfigError(usage)
        numeric = isinstance(default, int | float) and not isinstance(default, bool)
        if not numeric:
            raise ConfigError(f"--space {item}: {name} is a {type(default).__name__}, not a "
                              f"number; search it with {name}=choice:A,B")
        try:
            low, high = ((int(b) for b in bounds) if kind == "int" else
                         (float(b) for b in bounds))
        except ValueError:
            raise ConfigError(f"--space {item}: {kind} bounds must be "
                              f"{'whole numbers' if kind == 'int' else 'numbers'}, got "
                              f"{bounds[0]!r} and {bounds[1]!r}") from None
        if kind in ("uniform", "loguniform") and isinstance(default, int) and name != "ratio":
            raise ConfigError(f"--space {item}: {name} is a whole number; use "
                              f"{name}=int:LO:HI or choice")
        if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
            raise ConfigError(f"--space {item}: needs LO < HI, both finite, got {bounds[0]} and "
                              f"{bounds[1]}")
        if kind == "loguniform" and low <= 0:
            raise ConfigError(f"--space {item}: loguniform needs 0 < LO, got {bounds[0]}")
        space[name] = Dist(name, kind, float(low), float(high))
    return space


def coerce(name: str, value: Any) -> Any:
    """A searcher's value (a number, or a choice's text) as the config field's type."""
    if isinstance(value, str):
        return parse_value(name, value)
    default = getattr(TrainConfig(), name)
    if isinstance(default, bool):
        return bool(value)
    if isinstance(default, int):
        return int(value)
    if isinstance(default, float):
        return float(value)
    return value
