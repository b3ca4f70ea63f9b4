"""Writes tables and comparisons as GitHub markdown, self-contained HTML and CSV."""

from __future__ import annotations

import base64
import csv
import html
import re
from pathlib import Path

from tracking.inference.comparisons import Comparison
from tracking.tables import Cell, Column, Table

__all__ = ["LEGEND", "STYLE", "cell_text", "comparison_rows", "comparisons_html",
           "comparisons_markdown", "header", "inline_html", "inline_png", "table_html",
           "table_markdown", "write_comparisons_csv", "write_table_csv"]

MISSING = "—"
LEGEND = ("mean ± std over seeds (ddof 0), seeds in parentheses; — = no finished run; bold = "
          "best of ours and, separately, best of the paper's in each row; (paper) = the "
          "published value")


def header(column: Column) -> str:
    return f"{column.label} ({column.source})"


def cell_text(cell: Cell | None, decimals: int) -> str:
    if cell is None:
        return MISSING
    text = f"{cell.mean:.{decimals}f}"
    if cell.std is not None:
        text += f" ± {cell.std:.{decimals}f}"
    return text


def _seeds(cell: Cell | None, column: Column) -> str:
    return f" ({cell.seeds})" if cell is not None and column.source == "ours" else ""


def table_markdown(table: Table) -> str:
    lines = ["| Task | " + " | ".join(header(c) for c in table.columns) + " |",
             "|---|" + "---:|" * len(table.columns)]
    for task in table.tasks:
        cells = []
        for column in table.columns:
            cell = table.cell(task, column)
            text = cell_text(cell, table.spec.decimals)
            cells.append((f"**{text}**" if cell is not None and cell.bold else text) +
                         _seeds(cell, column))
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_html(table: Table) -> str:
    head = "".join(f"<th>{html.escape(header(c))}</th>" for c in table.columns)
    rows = []
    for task in table.tasks:
        cells = []
        for column in table.columns:
            cell = table.cell(task, column)
            text = html.escape(cell_text(cell, table.spec.decimals))
            if cell is not None and cell.bold:
                text = f"<b>{text}</b>"
            css = f' class="{column.source}"' + (' data-missing="1"' if cell is None else "")
            cells.append(f"<td{css}>{text}{html.escape(_seeds(cell, column))}</td>")
        rows.append(f"<tr><th>{html.escape(task)}</th>{''.join(cells)}</tr>")
    return f"<table><thead><tr><th>Task</th>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def write_table_csv(table: Table, path: Path) -> Path:
    """Long format: one line per (task, column), missing cells included with 0 seeds."""
    with path.open("w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(["task", "column", "source", "mean", "std", "seeds", "bold"])
        for task in table.tasks:
            for column in table.columns:
                cell = table.cell(task, column)
                writer.writerow([
                    task, column.label, column.source,
                    "" if cell is None else repr(cell.mean),
                    "" if cell is None or cell.std is None else repr(cell.std),
                    0 if cell is None else cell.seeds, int(cell is not None and cell.bold)])
    return path


def _interval(triple: tuple[float, float, float], decimals: int = 1) -> str:
    point, low, high = triple
    return f"{point:.{decimals}f} [{low:.{decimals}f}, {high:.{decimals}f}]"


COMPARISON_HEADERS = ("Table", "Baseline", "Tasks", "Runs (PREFORL / baseline)",
                      "IQM PREFORL [95% CI]", "IQM baseline [95% CI]",
                      "P(PREFORL > baseline) [95% CI]")


def comparison_rows(comparisons: list[Comparison]) -> list[list[str]]:
    return [[f"{c.table} ({c.suite})" + (f" [{c.setting}]" if c.setting else ""), c.baseline,
             str(len(c.tasks)),
             f"{c.preforl_runs} / {c.baseline_runs}", _interval(c.preforl_iqm),
             _interval(c.baseline_iqm), _interval(c.improvement, 2)] for c in comparisons]


def comparisons_markdown(comparisons: list[Comparison]) -> str:
    lines = ["| " + " | ".join(COMPARISON_HEADERS) + " |", "|---" * len(COMPARISON_HEADERS) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in comparison_rows(comparisons)]
    return "\n".join(lines)


def comparisons_html(comparisons: list[Comparison]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in COMPARISON_HEADERS)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in row) + "</tr>"
                   for row in comparison_rows(comparisons))
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def write_comparisons_csv(comparisons: list[Comparison], path: Path) -> Path:
    with path.open("w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(["table", "suite", "baseline", "setting", "tasks", "preforl_runs", "baseline_runs",
                         "preforl_iqm", "preforl_low", "preforl_high", "baseline_iqm",
                         "baseline_low", "baseline_high", "p_improvement", "p_low", "p_high"])
        for c in comparisons:
            writer.writerow([c.table, c.suite, c.baseline, c.setting, " ".join(c.tasks), c.preforl_runs,
                             c.baseline_runs, *c.preforl_iqm, *c.baseline_iqm, *c.improvement])
    return path


_CODE_SPAN = re.compile(r"`([^`\n]+)`")


def inline_html(text: str) -> str:
    """A line of the report's markdown as HTML: escaped, its `inline code` spans as <code>."""
    parts = _CODE_SPAN.split(text)  # odd items: the code spans' contents
    return "".join(f"<code>{html.escape(part)}</code>" if i % 2 else html.escape(part)
                   for i, part in enumerate(parts))


def inline_png(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"></figure>'


STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1400px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
thead th { background: #f2f2f2; } tbody th { text-align: left; }
td.paper { color: #555; background: #fafafa; } td[data-missing] { color: #aaa; }
figure { margin: 1em 0; } figure img { max-width: 100%; }
.legend { color: #555; font-size: 13px; }
code { font-family: ui-monospace, monospace; background: #f2f2f2; padding: 0 3px; }
"""
