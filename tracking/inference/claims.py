"""The paper's claims, kept as data in ``paper_claims.csv``.

One row per claim: ``id``; ``claim``, the paper's statement in short; ``where`` it is made
(table, figure, section); ``kind``, ``superiority`` (A beats B by more than ``min_effect``) or
``equivalence`` (each value of A is within ±``margin`` of B, the default setting); ``suite``,
where the paper makes it (its variants too: suites named ``SUITE-...``, such as
``metaworld-full-demos``), and ``any_suite`` 1 for a claim about the method, checked on every
suite that has the runs (a suite other than the paper's is flagged); the runs: ``ablation``
(their ablation tag) and ``param``, ``algo`` (A and B are algorithms) or a hyperparameter (A
and B are its values, space-separated, of PREFORL's runs; in a superiority claim A's values
are pooled into one group, and B's), or several joined by ``+`` (``algo+policy``: A
``preforl+fixed_var``, B ``bc+gaussian``, runs whose settings differ in both); ``per_task``
1 for a verdict per task besides the aggregate one; ``table``, the paper's table whose
numbers give the paper's own effect per task; ``paper_obs``, ``paper_seeds``,
``paper_episodes``, the paper's setting (empty: unstated).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from tracking.tables import PAPER_NAMES

__all__ = ["PAPER_CLAIMS", "Claim", "load_claims", "of_suite", "same_value"]

PAPER_CLAIMS = Path(__file__).parents[1] / "paper_claims.csv"
SYMBOLS = {"sigma": "σ", "lam": "λ"}


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    where: str
    kind: str  # superiority | equivalence
    suite: str
    any_suite: bool
    ablation: str
    param: str  # "algo" or a hyperparameter
    a: tuple[str, ...]
    b: tuple[str, ...]
    min_effect: float
    margin: float
    per_task: bool
    table: int | None
    paper_obs: str = ""
    paper_seeds: str = ""
    paper_episodes: str = ""

    def pairs(self) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
        """(A values, B values) compared: one pair, or one per value of A (equivalence)."""
        return [((v,), self.b) for v in self.a] if self.kind == "equivalence" else [(self.a, self.b)]

    @property
    def names(self) -> tuple[str, ...]:
        """The compared params: ``algo``, a hyperparameter, or several joined by ``+``
        (``algo+policy``: each value names them all, ``bc+gaussian``)."""
        return tuple(self.param.split("+"))

    def parts(self, value: str) -> dict[str, str]:
        """One side's value as {param: value} (``bc+gaussian`` -> algo bc, policy gaussian)."""
        return dict(zip(self.names, value.split("+"), strict=True))

    def label(self, values: Sequence[str]) -> str:
        if len(self.names) > 1:
            return " + ".join(compound_label(self.parts(v)) for v in values)
        if self.param == "algo":
            return " + ".join(PAPER_NAMES.get(v, v) for v in values)
        name = SYMBOLS.get(self.param, self.param)
        shown = [format_value(self.param, v) for v in values]
        return f"{name}={shown[0]}" if len(shown) == 1 else f"{name} ∈ {{{', '.join(shown)}}}"

    @property
    def paper_setting(self) -> str:
        parts = [self.suite, f"obs={self.paper_obs or 'unstated'}", "profile=paper",
                 f"{self.paper_seeds or 'unstated'} seeds",
                 f"{self.paper_episodes or 'unstated'} episodes"]
        return ", ".join(parts)


@cache
def load_claims(path: Path = PAPER_CLAIMS) -> tuple[Claim, ...]:
    with path.open(newline="") as file:
        return tuple(Claim(
            row["id"], row["claim"], row["where"], row["kind"], row["suite"],
            row["any_suite"] == "1", row["ablation"], row["param"], tuple(row["a"].split()),
            tuple(row["b"].split()), float(row["min_effect"] or 0), float(row["margin"] or 0),
            row["per_task"] == "1", int(row["table"]) if row["table"] else None,
            row["paper_obs"], row["paper_seeds"], row["paper_episodes"])
            for row in csv.DictReader(file))


def compound_label(parts: dict[str, str]) -> str:
    """``PREFORL (policy=fixed_var)``: the algorithm, then the other compared params."""
    algo = parts.get("algo")
    rest = ", ".join(f"{SYMBOLS.get(k, k)}={format_value(k, v)}" for k, v in parts.items()
                     if k != "algo")
    return f"{PAPER_NAMES.get(algo, algo)} ({rest})" if algo else rest


def same_value(x: str, y: str) -> bool:
    try:
        return float(x) == float(y)
    except ValueError:
        return x == y


def format_value(param: str, value: str) -> str:
    try:
        number = float(value)
    except ValueError:
        return value
    if math.isinf(number):
        return "∞"
    return f"{100 * number:g}%" if param == "sigma" else f"{number:g}"


def of_suite(suite: str, claimed: str) -> bool:
    """``suite`` is ``claimed`` or one of its variants (``metaworld-full-demos``)."""
    return suite == claimed or suite.startswith(f"{claimed}-")
