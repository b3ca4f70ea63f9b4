"""``python -m tracking.report --tracking-uri URI --experiment NAME --out DIR``

Rebuilds the paper's tables (1-9) and figures (3, 4) from whatever finished runs the
experiments hold, beside the published numbers, with IQM / bootstrap / probability-of-improvement
comparisons, and a verdict on each of the paper's claims (``tracking.inference``) with performance
profiles and IQM-over-training curves per compared pair. Writes ``DIR/report.md``,
``DIR/report.html`` (one file, figures inline), one CSV per table, ``comparisons.csv``,
``claims.csv`` and the PNG figures, and logs them all as artifacts (``report/``) of the sweeps'
parent runs.
"""

from __future__ import annotations

import argparse
import html
import sys
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from preforl.catalog import get_spec
from preforl.errors import PreforlError
from tracking import schema
from tracking.dashboard import FOREST, dashboard_html, dashboard_markdown, forest_plot
from tracking.figures import sigma_effect, training_curves
from tracking.inference.calibration import rule_coverage
from tracking.inference.comparisons import Comparison, build_comparisons
from tracking.inference.figures import claim_figures
from tracking.inference.render import (
    CLAIMS_STYLE,
    Coverage,
    claims_html,
    claims_markdown,
    write_claims_csv,
)
from tracking.inference.rows import ClaimRow, build_claims
from tracking.mlflow_logger import DEFAULT_TRACKING_URI, MlflowLogger, TrackingError, make_client
from tracking.render import (
    LEGEND,
    STYLE,
    comparisons_html,
    comparisons_markdown,
    inline_html,
    inline_png,
    table_html,
    table_markdown,
    write_comparisons_csv,
    write_table_csv,
)
from tracking.results import LoadedRuns, load_runs
from tracking.results_page import FINDINGS, write_results_page
from tracking.search_report import add_search_sections
from tracking.tables import TABLES, Table, build_tables

__all__ = ["Report", "build_report", "main", "parser"]


@dataclass
class Report:
    out: Path
    tables: list[Table]
    comparisons: list[Comparison]
    figures: list[tuple[str, Path]]  # (caption, png)
    runs: LoadedRuns
    claims: list[ClaimRow] = field(default_factory=list)
    coverage: Coverage = field(default_factory=dict)  # the rule's, measured on these runs
    forest: Path | None = None  # every claim row's effect and interval (the first screen)
    experiments: tuple[str, ...] = ()  # what it was built from

    @property
    def markdown(self) -> Path:
        return self.out / "report.md"

    @property
    def html(self) -> Path:
        return self.out / "report.html"


def build_report(tracking_uri: str, experiments: list[str], out: str | Path, *,
                 log_to_mlflow: bool = True) -> Report:
    """Reads the runs, writes every output to ``out`` and (optionally) logs it to MLflow."""
    client = make_client(tracking_uri, must_exist=True)
    runs = load_runs(client, experiments)
    if not runs.results:
        skipped = runs.skipped_text
        raise TrackingError(
            f"experiment(s) {', '.join(experiments)} at {tracking_uri} hold no finished, "
            f"evaluated trial run{f' ({skipped})' if skipped else ''}: run or finish a sweep "
            f"first (python sweeps/run.py --suite SUITE --experiment NAME [--resume])")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise PreforlError(f"cannot create --out {out} ({error.strerror}); pass a writable folder") \
            from None
    report = Report(out, build_tables(runs.results), build_comparisons(runs.results), [], runs,
                    experiments=tuple(experiments))
    for suite in dict.fromkeys(r.suite for r in runs.results):
        path = training_curves(runs.results, suite, out / f"figure3_{suite}.png")
        if path:
            report.figures.append((f"Figure 3: training curves, {suite}", path))
    path = sigma_effect(runs.results, out / "figure4_sigma.png")
    if path:
        report.figures.append(("Figure 4: effect of σ", path))
    claims = build_claims(runs.results)
    report.claims = claims.rows
    report.coverage = rule_coverage(claims.contrasts)
    report.forest = forest_plot(report.claims, out / FOREST)
    report.figures += claim_figures(claims.contrasts, out)
    write_claims_csv(report.claims, out / "claims.csv")
    for table in report.tables:
        write_table_csv(table, out / f"{table.spec.name}.csv")
    if report.comparisons:
        write_comparisons_csv(report.comparisons, out / "comparisons.csv")
    # one experiment names the report; several would fill its first screen: the summary lists them
    title = (f"PREFORL report: {experiments[0]}" if len(experiments) == 1
             else f"PREFORL report: {len(experiments)} experiments")
    report.markdown.write_text(_markdown(report, title, tracking_uri))
    report.html.write_text(_html(report, title, tracking_uri))
    add_search_sections(client, runs, out, report.markdown, report.html)  # search sweeps' section
    if (out / FINDINGS).exists():  # a results folder: its README from the findings and this
        write_results_page(report, client)
    if log_to_mlflow:
        for run_id in runs.parent_run_ids:
            MlflowLogger(client, run_id).log_artifact(out, schema.ARTIFACT_REPORT)
    return report


def _summary(report: Report, tracking_uri: str) -> list[str]:
    runs = report.runs
    skipped = runs.skipped_text
    shown = {t.spec.number for t in report.tables}
    missing = [str(n) for n in dict.fromkeys(s.number for s in TABLES) if n not in shown]
    experiments = report.experiments
    lines = [f"Built {datetime.now(UTC):%Y-%m-%d %H:%M} UTC from {tracking_uri}: "
             f"{len(runs.results)} finished trial runs"
             + (f" of experiments {', '.join(experiments)}" if len(experiments) > 1 else "")
             + (f" (left out: {skipped})" if skipped else "")
             + ". Scores are each run's last `eval/score`"
             + "".join(f"; {suite}: {get_spec(suite).headline}"
                       for suite in sorted({r.suite for r in runs.results})) + "."]
    rules = sorted({(r.suite, r.task, r.success_rule) for r in runs.results if r.success_rule})
    if rules:  # datasets split by a rule of their own (suite minari; the paper has no numbers)
        lines.append("D+ (the successful trajectories) by dataset: " + "; ".join(
            f"{suite} `{task}`: {rule}" for suite, task, rule in rules) + ".")
    if missing:
        lines.append(f"Tables with no runs yet: {', '.join(missing)}.")
    lines.append("The paper gives no numbers for Table 7 (its text has only the caption) nor for "
                 "Figures 3-4 (plots only): those show ours alone.")
    return lines


def _markdown(report: Report, title: str, tracking_uri: str) -> str:
    parts = [f"# {title}", "", "## Verdicts", "", dashboard_markdown(report.claims, report.forest),
             "", *_summary(report, tracking_uri), "", f"Cells: {LEGEND}.", "",
             "## Claims: the paper's claims and our verdicts", "",
             claims_markdown(report.claims, report.coverage), "", "CSV: `claims.csv`.", ""]
    for table in report.tables:
        parts += [f"## Table {table.spec.number}: {table.spec.title}", "",
                  f"{table.runs} runs; CSV: `{table.spec.name}.csv`. {table.spec.note}".rstrip(), "",
                  table_markdown(table), ""]
    if report.comparisons:
        parts += ["## PREFORL against the baselines (IQM, stratified bootstrap, P(improvement))", "",
                  _COMPARISON_NOTE, "", comparisons_markdown(report.comparisons), ""]
    for caption, path in report.figures:
        parts += [f"## {caption}", "", f"![{caption}]({path.name})", ""]
    return "\n".join(parts)


def _html(report: Report, title: str, tracking_uri: str) -> str:
    forest = ("" if report.forest is None else
              inline_png(report.forest, "every claim row's effect and 95% interval"))
    body = [f"<h1>{html.escape(title)}</h1>", dashboard_html(report.claims, forest),
            *(f"<p>{inline_html(line)}</p>" for line in _summary(report, tracking_uri)),
            f'<p class="legend">Cells: {html.escape(LEGEND)}.</p>',
            "<h2>Claims: the paper's claims and our verdicts</h2>",
            claims_html(report.claims, report.coverage)]
    for table in report.tables:
        body += [f"<h2>Table {table.spec.number}: {html.escape(table.spec.title)}</h2>",
                 f'<p class="legend">{table.runs} runs. {inline_html(table.spec.note)}</p>',
                 table_html(table)]
    if report.comparisons:
        body += ["<h2>PREFORL against the baselines</h2>",
                 f'<p class="legend">{inline_html(_COMPARISON_NOTE)}</p>',
                 comparisons_html(report.comparisons)]
    for caption, path in report.figures:
        body += [f"<h2>{html.escape(caption)}</h2>", inline_png(path, caption)]
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(title)}</title><style>{STYLE}{CLAIMS_STYLE}{_BADGES}</style></head>"
            f"<body>{''.join(body)}</body></html>\n")


_BADGES = (".badge { color: white; padding: 2px 8px; margin-right: 6px; border-radius: 4px; "
           "font-weight: bold; } #dashboard img { max-width: 100%; }")

_COMPARISON_NOTE = (
    "Interquartile mean of the final scores pooled over tasks and seeds, with a 95% stratified "
    "bootstrap interval (seeds resampled within each task, 2000 resamples, seed 0); probability "
    "of improvement = mean over tasks of P(a PREFORL run beats a baseline run), ties counting "
    "1/2 (Agarwal et al., 2021). Only tasks that both algorithms have runs for are compared.")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tracking.report",
        description="Rebuild the paper's tables and figures from the runs an MLflow store holds.")
    p.add_argument("--tracking-uri", default=DEFAULT_TRACKING_URI, help="MLflow tracking URI")
    p.add_argument("--experiment", action="append", required=True,
                   help="MLflow experiment (a sweep's name); repeat to combine several sweeps")
    p.add_argument("--out", required=True, help="folder for report.md, report.html, CSVs, PNGs")
    p.add_argument("--no-log", action="store_true",
                   help="do not log the report as artifacts of the sweeps' parent runs")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        report = build_report(args.tracking_uri, args.experiment, args.out,
                              log_to_mlflow=not args.no_log)
    except PreforlError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{report.markdown}\n{report.html}\n({len(report.tables)} tables, "
          f"{len(report.figures)} figures, {len(report.runs.results)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
