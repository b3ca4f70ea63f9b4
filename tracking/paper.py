"""The paper's published numbers (Tables 1-9), kept as data in ``paper_results.csv``.

One row per published cell: ``table, task, method, setting, mean, std, note``. ``setting`` is
empty for the main tables and ``name=value`` for the ablations (``lam=0.5``, ``ratio=inf``);
``std`` is empty where the paper gives none. Table 7's numbers are not in the paper's text, and
Figures 3-4 are plots only, so neither has rows here.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from functools import cache
from pathlib import Path

__all__ = ["PaperCell", "paper_cells", "table_cells"]

PAPER_RESULTS = Path(__file__).with_name("paper_results.csv")


@dataclass(frozen=True)
class PaperCell:
    table: int
    task: str
    method: str  # as the paper spells it: PREFORL, BC, CPL, ReBRAC, ...
    setting: str  # "" or "name=value"
    mean: float
    std: float | None


@cache
def paper_cells() -> tuple[PaperCell, ...]:
    with PAPER_RESULTS.open(newline="") as file:
        return tuple(
            PaperCell(int(row["table"]), row["task"], row["method"], row["setting"],
                      float(row["mean"]), float(row["std"]) if row["std"] else None)
            for row in csv.DictReader(file))


def table_cells(table: int) -> tuple[PaperCell, ...]:
    """The paper's cells of one table, in the paper's column order."""
    return tuple(cell for cell in paper_cells() if cell.table == table)
