"""A results folder's ``README.md``, written by the report: it reads like a paper's results
section, and its numbers are the report's.

The report writes it when its ``--out`` folder holds ``FINDINGS.md``, the hand-written part::

    # Campaign cpu: PREFORL on what a 2-core CPU runs      <- the title
    One paragraph: what this is.                            <- the opening
    ## Findings                                             <- at most ten bullets
    - ...
    ## Reproduce                                            <- the one command
    ## Machine                                              <- machine and versions
    (any other ## section is kept, after the findings)

Generated around it: the setting against the paper's (one table), the claims with their
verdicts (the report's own rows: the numbers of ``claims.csv``), the main table beside the
paper's numbers, two or three figures, and the trials and wall time the MLflow store recorded.
The log of machines, restarts and commits belongs in ``LOG.md`` beside it, linked, not here.
"""

from __future__ import annotations

import re
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from preforl.catalog import get_spec
from preforl.errors import PreforlError
from tracking.dashboard import FOREST, dashboard_markdown
from tracking.inference.render import effect_text
from tracking.inference.rows import MEAN_OVER_TASKS, ClaimRow
from tracking.render import table_markdown

if TYPE_CHECKING:
    from tracking.report import Report

__all__ = ["FINDINGS", "MAX_FINDINGS", "Findings", "read_findings", "write_results_page"]

FINDINGS = "FINDINGS.md"
MAX_FINDINGS = 10
_REQUIRED = ("Findings", "Reproduce", "Machine")


@dataclass(frozen=True)
class Findings:
    title: str
    opening: str
    sections: dict[str, str]  # "## name" -> its text, in the file's order


def read_findings(path: Path) -> Findings:
    """``FINDINGS.md``, checked: a title, the three sections, at most ten findings."""
    text = path.read_text()
    title = re.search(r"^# (.+)$", text, re.M)
    if title is None:
        raise PreforlError(f"{path}: needs a title line, '# ...'")
    parts = re.split(r"^## (.+)$", text[title.end():], flags=re.M)
    sections = {name.strip(): body.strip() for name, body in zip(parts[1::2], parts[2::2],
                                                                   strict=True)}
    missing = [name for name in _REQUIRED if name not in sections]
    if missing:
        raise PreforlError(f"{path}: needs the sections {', '.join(f'## {m}' for m in missing)}")
    bullets = [line for line in sections["Findings"].splitlines() if line.startswith("- ")]
    if len(bullets) > MAX_FINDINGS:
        raise PreforlError(f"{path}: {len(bullets)} findings; a results page keeps at most "
                           f"{MAX_FINDINGS} (move the rest to a reading)")
    return Findings(title.group(1).strip(), parts[0].strip(), sections)


def _setting_table(report: Report) -> list[str]:
    """Ours against the paper's, per suite: observations, profile, steps, network, seeds,
    evaluation episodes."""
    lines = ["| suite | | here | the paper |", "|---|---|---|---|"]
    by_suite: dict[str, list] = defaultdict(list)
    for run in report.runs.results:
        by_suite[run.suite].append(run)
    for suite, runs in by_suite.items():
        paper = get_spec(suite).profile_values("paper")
        seeds: Counter = Counter()
        for run in runs:
            seeds[(run.task, run.algo, run.setting())] += 1

        def values(name: str, runs: list = runs) -> str:
            return ", ".join(sorted({r.params.get(name, "?") for r in runs}))

        rows = [("observations", values("obs"), "image" if suite.startswith("metaworld")
                 else "state"),
                ("profile", ", ".join(sorted({r.profile or "?" for r in runs})), "paper"),
                ("gradient steps", values("steps"), str(paper.get("steps", "?"))),
                ("MLP hidden sizes", values("hidden"), _text(paper.get("hidden", "?"))),
                ("seeds a setting", f"{min(seeds.values())}-{max(seeds.values())}"
                 if len(set(seeds.values())) > 1 else str(min(seeds.values())), "5"),
                ("evaluation episodes", values("eval_episodes"),
                 str(paper.get("eval_episodes", "?")))]
        lines += [f"| {suite if i == 0 else ''} | {name} | {ours} | {theirs} |"
                  for i, (name, ours, theirs) in enumerate(rows)]
    return lines


def _text(value: object) -> str:
    return ",".join(str(v) for v in value) if isinstance(value, tuple) else str(value)


def _claims_table(rows: list[ClaimRow]) -> list[str]:
    """Each claim's rows that pool tasks (or its task rows where none does): the report's."""
    lines = ["| claim | comparison | scope | setting | effect [95% CI] | verdict | Holm |",
             "|---|---|---|---|---|---|---|"]
    pooled = {row.claim.id for row in rows if row.statistic == MEAN_OVER_TASKS}
    for row in rows:
        if row.verdict is None or (row.claim.id in pooled and row.statistic != MEAN_OVER_TASKS):
            continue
        lines.append(f"| {row.claim.id} | {row.comparison} | {row.scope} | {_setting(row)} | "
                     f"{effect_text(row)} | {row.outcome} | {row.holm or '—'} |")
    return lines


def _setting(row: ClaimRow) -> str:
    """Suite, observations, profile and what sets the row's setting apart (seeds and
    episodes left out: the setting table has them)."""
    head = row.setting.split(", seeds")[0]
    variant = row.setting.split(" episodes, ", 1)[1] if " episodes, " in row.setting else ""
    return f"{head}, {variant}" if variant else head


def _wall_time(report: Report, client) -> str:
    spans = []
    for run_id in report.runs.parent_run_ids:
        info = client.get_run(run_id).info
        if info.end_time:
            spans.append((info.end_time - info.start_time) / 3.6e6)
    return (f"{sum(spans):.1f} h over {len(spans)} sweeps (each sweep's parent run, first start "
            f"to last end, restarts included)" if spans else "not recorded")


def write_results_page(report: Report, client) -> Path:
    """``README.md`` in the report's folder from its ``FINDINGS.md`` and the report."""
    findings = read_findings(report.out / FINDINGS)
    mains = [t for t in report.tables if not t.spec.param]
    main = max(mains, key=lambda t: t.runs) if mains else None  # the table most runs went to
    lines = [f"# {findings.title}", "", findings.opening, "",
             "## Setting against the paper's", "", *_setting_table(report), "",
             "## Claims", "", dashboard_markdown(report.claims, report.out / FOREST
                                                  if (report.out / FOREST).exists() else None),
             "", *_claims_table(report.claims), "",
             "Every row, per task too, with its method and setting: `report.md`, \"Claims\", "
             "and `claims.csv`.", ""]
    if main is not None:
        lines += [f"## Table {main.spec.number}: {main.spec.title}", "",
                  f"{main.runs} runs, beside the paper's numbers. {main.spec.note}".rstrip(), "",
                  table_markdown(main), ""]
    figures = [f for f in report.figures if main and f[1].name == f"figure3_{main.spec.suite}.png"]
    pooled = [row for row in report.claims if row.statistic == MEAN_OVER_TASKS]
    if pooled:  # the claim figure of the row that pools the most tasks
        headline = max(pooled, key=lambda row: len(row.tasks))
        setting = headline.setting_without_seeds
        figures += [f for f in report.figures if f[1].name.startswith(f"claim_{headline.claim.id}")
                    and f[0].endswith(f"({setting})")][:1]
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{caption}]({path.name})\n\n*{caption}*\n" for caption, path in figures]
    lines += ["## Findings", "", findings.sections["Findings"], ""]
    for name, body in findings.sections.items():
        if name not in _REQUIRED:
            lines += [f"## {name}", "", body, ""]
    lines += ["## Reproduce", "", findings.sections["Reproduce"], "",
              "## Machine, versions, trials and wall time", "", findings.sections["Machine"], "",
              f"Trials: {len(report.runs.results)} finished trial runs. Wall time: "
              f"{_wall_time(report, client)}.", ""]
    extra = [name for name in ("LOG.md", "READINGS.md") if (report.out / name).exists()]
    lines += ["The full report: [report.md](report.md) ([report.html](report.html), one file)"
              + "".join(f"; [{name}]({name})" for name in extra) + "."]
    path = report.out / "README.md"
    path.write_text("\n".join(lines) + "\n")
    return path
