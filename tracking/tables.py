"""The paper's Tables 1-9 rebuilt from run results, next to the published numbers.

Each table is a ``TableSpec`` (data): which suite and ablation its runs come from, and its
columns: algorithms for the main tables, values of one hyperparameter for the ablations. A cell
is the mean ± std (population, ddof 0) of the final score over seeds, with the number of seeds;
a cell without runs is missing. In every row the best of our cells is bold, and separately the
best of the paper's (when a row has at least two cells of that kind).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from preforl.catalog import get_spec
from tracking.paper import PaperCell, table_cells
from tracking.results import RunResult

__all__ = ["Cell", "Column", "PAPER_NAMES", "TABLES", "Table", "TableSpec", "build_table",
           "build_tables", "mean_std"]

PAPER_NAMES = {"preforl": "PREFORL", "bc": "BC", "cpl": "CPL"}


@dataclass(frozen=True)
class TableSpec:
    number: int
    title: str
    suite: str
    ablation: str = "none"
    algos: tuple[str, ...] = ()  # main tables: one column per algorithm
    param: str | None = None  # ablation tables: one column per value of this hyperparameter
    shown_when: tuple[str, ...] = ()  # algorithms whose runs make the table appear (default: any)
    decimals: int = 1
    note: str = ""  # how the paper's setting differs, shown under the title

    @property
    def name(self) -> str:
        return f"table{self.number}_{self.suite}" + (f"_{self.ablation}" if self.param else "")


_IMAGES = ("The paper's numbers come from 84x84 RGB observations with a fine-tuned ResNet-50 "
           "(`--set obs=image --set encoder=resnet50`); its 16th cell repeats the heading Soccer, "
           "so door-open has no published value.")

_FULL_DEMOS = ("Not one of the paper's settings: the demonstrations run the whole 500-step "
               "episode instead of stopping after the first success (a reading of the gap to "
               "the paper). The paper's columns are its Table 4, from images.")
_ON_METAWORLD = ("The paper ran this grid on Adroit; these runs are on MetaWorld (Adroit's "
                 "published data may be out of reach, as on a machine without a network), "
                 "where the paper gives no numbers.")

# Tables 5-7 on MetaWorld and Table 4 on full-length demonstrations: the paper's grids in the
# settings a CPU campaign runs them in (sweeps/campaigns/cpu.toml), after the paper's own
TABLES: tuple[TableSpec, ...] = (
    TableSpec(1, "Adroit: D4RL normalized score", "adroit", algos=("preforl", "bc", "cpl")),
    TableSpec(2, "Sparse-MuJoCo: success rate (%)", "sparse-mujoco", algos=("preforl", "cpl", "bc")),
    TableSpec(3, "Maze2D: goals reached per episode", "maze2d", algos=("preforl", "cpl", "bc"),
              decimals=2),
    TableSpec(4, "MetaWorld: success rate (%), PREFORL against BC", "metaworld",
              algos=("preforl", "bc"), note=_IMAGES),
    TableSpec(4, "MetaWorld, full-length demonstrations: success rate (%), PREFORL against BC",
              "metaworld-full-demos", algos=("preforl", "bc"), note=_FULL_DEMOS),
    TableSpec(5, "Degraded-to-preferred ratio (Adroit, PREFORL)", "adroit", "ratio", param="ratio"),
    TableSpec(5, "Degraded-to-preferred ratio (MetaWorld, PREFORL)", "metaworld", "ratio",
              param="ratio", note=_ON_METAWORLD),
    TableSpec(6, "Contrastive bias λ (Adroit, PREFORL)", "adroit", "lambda", param="lam"),
    TableSpec(6, "Contrastive bias λ (MetaWorld, PREFORL)", "metaworld", "lambda", param="lam",
              note=_ON_METAWORLD),
    TableSpec(7, "Segment length k, window 200 (Adroit, PREFORL)", "adroit", "k", param="k"),
    TableSpec(7, "Segment length k, window 200 (MetaWorld, PREFORL)", "metaworld", "k", param="k",
              note=_ON_METAWORLD),
    TableSpec(8, "MetaWorld: CPL and PREFORL, success rate (%)", "metaworld",
              algos=("preforl", "cpl"), shown_when=("cpl",)),
    TableSpec(9, "AntMaze: success rate (%)", "antmaze", algos=("preforl", "bc")),
)


@dataclass(frozen=True)
class Column:
    label: str  # "PREFORL", "ReBRAC", "λ=0.25", ...
    source: str  # "ours" or "paper"
    key: tuple | str | float  # ours: (algo or value, setting); paper: method or value


@dataclass(frozen=True)
class Cell:
    mean: float
    std: float | None
    seeds: int  # 0 for the paper's cells
    bold: bool = False


@dataclass(frozen=True)
class Table:
    spec: TableSpec
    tasks: tuple[str, ...]
    columns: tuple[Column, ...]
    cells: dict[tuple[str, Column], Cell]  # missing cells are absent
    runs: int

    def cell(self, task: str, column: Column) -> Cell | None:
        return self.cells.get((task, column))


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and population standard deviation (ddof 0) of a score over seeds."""
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std())


def build_tables(results: Iterable[RunResult]) -> list[Table]:
    """The tables that have runs among ``results``, in the paper's order."""
    results = list(results)
    return [table for spec in TABLES if (table := build_table(spec, results)) is not None]


def build_table(spec: TableSpec, results: list[RunResult]) -> Table | None:
    runs = [r for r in results if r.suite == spec.suite and r.ablation == spec.ablation]
    if spec.param:
        runs = [r for r in runs if r.algo == "preforl" and spec.param in r.params]
    else:
        runs = [r for r in runs if r.algo in spec.algos]
    if not any(r.algo in (spec.shown_when or spec.algos or ("preforl",)) for r in runs):
        return None
    tasks_here = set(get_spec(spec.suite).tasks)  # a table's grid run on another suite: none
    paper = tuple(cell for cell in table_cells(spec.number) if cell.task in tasks_here)
    scores: dict[tuple[str, tuple], list[float]] = defaultdict(list)
    for run in runs:
        scores[(run.task, _column_key(spec, run))].append(run.score)
    columns = _columns(spec, paper, {key for _, key in scores})
    cells: dict[tuple[str, Column], Cell] = {}
    for column in columns:
        if column.source == "ours":
            for (task, key), values in scores.items():
                if key == column.key:
                    mean, std = mean_std(values)
                    cells[(task, column)] = Cell(mean, std, len(values))
        else:
            for p in paper:
                if _paper_key(spec, p) == column.key:
                    cells[(p.task, column)] = Cell(p.mean, p.std, 0)
    tasks = tuple(get_spec(spec.suite).in_task_order(task for task, _ in cells))
    return Table(spec, tasks, tuple(columns), _embolden(cells, tasks, columns), len(runs))


def _column_key(spec: TableSpec, run: RunResult) -> tuple[str | float, str]:
    """(algorithm or swept value, the run's other swept values): the column a run counts in."""
    if spec.param:
        return _value(run.params[spec.param]), run.setting(without=spec.param)
    return run.algo, run.setting()


def _value(text: str) -> float:
    return math.inf if text == "inf" else float(text)


def _paper_key(spec: TableSpec, cell: PaperCell) -> str | float | None:
    """The column a paper cell belongs to; None for cells outside the table's columns."""
    if spec.param:
        name, _, value = cell.setting.partition("=")
        return _value(value) if name == spec.param else None
    return cell.method if not cell.setting else None


def _columns(spec: TableSpec, paper: tuple[PaperCell, ...], ours: set[tuple]) -> list[Column]:
    """Ours (one column per setting) beside the paper's for the same algorithm or value; the
    paper's other methods last. A table's algorithms always have a column, runs or not."""
    paper_keys = list(dict.fromkeys(k for c in paper if (k := _paper_key(spec, c)) is not None))
    if spec.param:
        # a swept parameter's columns are its values: numbers
        groups = [(v, f"{'λ' if spec.param == 'lam' else spec.param}="
                      f"{_format_value(cast(float, v))}", v)
                  for v in sorted({v for v, _ in ours} | set(paper_keys))]
    else:
        groups = [(a, PAPER_NAMES[a], PAPER_NAMES[a]) for a in spec.algos]
    columns = []
    for key, label, paper_key in groups:
        settings = sorted(s for k, s in ours if k == key) or ([""] if not spec.param else [])
        columns += [Column(label + (f" [{s}]" if s else ""), "ours", (key, s)) for s in settings]
        if paper_key in paper_keys:
            columns.append(Column(label, "paper", paper_key))
    taken = {paper_key for _, _, paper_key in groups}
    columns += [Column(str(k), "paper", k) for k in paper_keys if k not in taken]
    return columns


def _format_value(value: float) -> str:
    return "∞" if math.isinf(value) else f"{value:g}"


def _embolden(cells: dict[tuple[str, Column], Cell], tasks: Sequence[str],
              columns: Sequence[Column]) -> dict[tuple[str, Column], Cell]:
    out = dict(cells)
    for task in tasks:
        for source in ("ours", "paper"):
            row = [(c, cells[(task, c)]) for c in columns if c.source == source and (task, c) in cells]
            if len(row) < 2:
                continue
            best = max(cell.mean for _, cell in row)
            for column, cell in row:
                if math.isclose(cell.mean, best, rel_tol=0, abs_tol=1e-9):
                    out[(task, column)] = Cell(cell.mean, cell.std, cell.seeds, bold=True)
    return out
