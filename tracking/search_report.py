"""The report's search section, one per search sweep (a parent run with the param ``search``):
its best configurations with their grouped score and 95% CI, the score against each searched
hyperparameter (one scatter panel per hyperparameter) and how many configurations the
scheduler stopped, and when.

A configuration's runs are its member runs (tag ``config``). Its score is
``tracking.objective.group_score_ci`` over their final ``eval/score`` with the sweep's own
statistic (param ``objective``). Only configurations whose every run finished to the end are
ranked; the ones a scheduler stopped (tag ``stopped_at_step``) are counted apart and drawn as
hollow markers at the score they had when stopped, never ranked or tabled with the others.
"""

from __future__ import annotations

import html
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from mlflow import MlflowClient
from mlflow.entities import Run
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

from tracking import schema
from tracking.figures import panel_grid, save_figure
from tracking.inference.aggregates import BOOTSTRAP_MIN_SEEDS
from tracking.objective import group_score_ci
from tracking.results import LoadedRuns, RunResult

__all__ = ["ConfigScore", "SearchSection", "add_search_sections", "search_sections"]

TOP = 10  # configurations in the best-configurations table


@dataclass(frozen=True)
class ConfigScore:
    key: str  # the configuration's name (tag config)
    values: dict[str, str]  # searched hyperparameter -> its value (MLflow param text)
    score: tuple[float, float, float]  # grouped score: point, 95% CI low, high
    runs: int  # member runs it is scored on
    stopped_at: int | None = None  # the step a scheduler stopped it at


@dataclass
class SearchSection:
    sweep: str
    search: str  # random | optuna
    space: str  # the --space text
    statistic: str  # mean | iqm
    scheduler: str
    searched: list[str]
    complete: list[ConfigScore]  # best first
    stopped: list[ConfigScore]
    partial: int  # configurations with a failed or unfinished run
    seeds: int = 0  # seeds a configuration runs on per task (0: not recorded)
    figure: Path | None = None
    logscale: set[str] = field(default_factory=set)

    @property
    def interval(self) -> str:
        """What the score's bracket is: a 95% CI, or with too few seeds only their range."""
        return "seeds' range" if 0 < self.seeds < BOOTSTRAP_MIN_SEEDS else "95% CI"

    @property
    def title(self) -> str:
        return f"Search {self.sweep}: {self.search} over {self.space}"

    def _lines(self) -> list[str]:
        total = len(self.complete) + len(self.stopped) + self.partial
        lines = [f"{total} configurations: {len(self.complete)} ran to the end, "
                 f"{len(self.stopped)} stopped early by the scheduler ({self.scheduler}), "
                 f"{self.partial} with a failed or unfinished run. Score: the {self.statistic} of "
                 f"the configuration's final eval/score over its tasks and seeds (per-suite "
                 f"normalised, tracking/objective.py) with a 95% stratified-bootstrap interval."]
        if 0 < self.seeds < BOOTSTRAP_MIN_SEEDS:
            lines.append(f"With {self.seeds} seeds per task the bootstrap interval is only the "
                         f"range of the seeds' scores, not a 95% interval: a configuration's rank "
                         f"here is a screening result; rerun the best ones on "
                         f"{BOOTSTRAP_MIN_SEEDS} or more fresh seeds before trusting it.")
        if self.stopped:
            when = Counter(c.stopped_at for c in self.stopped)
            lines.append("Stopped: " + ", ".join(
                f"{n} at step {step}" for step, n in sorted(when.items(), key=lambda i: i[0] or 0))
                + "; they are not ranked (their scores are from before the end).")
        return lines

    def _rows(self) -> list[list[str]]:
        return [[str(i), c.key, *(_shown(c.values.get(n, "?")) for n in self.searched),
                 f"{c.score[0]:.1f} [{c.score[1]:.1f}, {c.score[2]:.1f}]", str(c.runs)]
                for i, c in enumerate(self.complete[:TOP], 1)]

    def _header(self) -> list[str]:
        return ["rank", "configuration", *self.searched, f"{self.statistic} [{self.interval}]",
                "runs"]

    def markdown(self) -> list[str]:
        parts = [f"## {self.title}", ""]
        for line in self._lines():
            parts += [line, ""]
        if self.complete:
            header = self._header()
            parts += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
                      *("| " + " | ".join(row) + " |" for row in self._rows()), ""]
        if self.figure:
            parts += [f"![score against each searched hyperparameter]({self.figure.name})", ""]
        return parts

    def html(self) -> list[str]:
        from tracking.render import inline_png

        body = [f"<h2>{html.escape(self.title)}</h2>",
                *(f"<p>{html.escape(line)}</p>" for line in self._lines())]
        if self.complete:
            head = "".join(f"<th>{html.escape(h)}</th>" for h in self._header())
            rows = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in row) + "</tr>"
                           for row in self._rows())
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        if self.figure:
            body.append(inline_png(self.figure, "score against each searched hyperparameter"))
        return body


def _children(client: MlflowClient, parent: Run) -> list[Run]:
    runs: list[Run] = []
    token = None
    while True:
        page = client.search_runs(
            [parent.info.experiment_id], max_results=1000, page_token=token,
            filter_string=f"tags.`{MLFLOW_PARENT_RUN_ID}` = '{parent.info.run_id}'")
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def _last_score(client: MlflowClient, run_id: str) -> float | None:
    latest: dict[int, tuple[int, float]] = {}
    for metric in client.get_metric_history(run_id, schema.SCORE):
        if metric.step not in latest or metric.timestamp >= latest[metric.step][0]:
            latest[metric.step] = (metric.timestamp, metric.value)
    return latest[max(latest)][1] if latest else None


def search_sections(client: MlflowClient, runs: LoadedRuns, out: Path) -> list[SearchSection]:
    """One section per search sweep among ``runs``' parent runs; figures written to ``out``."""
    finished: dict[str, RunResult] = {r.run_id: r for r in runs.results}
    stopped_ids = {r.info.run_id for r in runs.stopped}
    sections = []
    for parent_id in runs.parent_run_ids:
        parent = client.get_run(parent_id)
        params = parent.data.params
        if "search" not in params:
            continue
        suite, statistic = params.get("suite", ""), params.get("objective", "mean")
        by_config: dict[str, list[Run]] = defaultdict(list)
        for child in _children(client, parent):
            if schema.CONFIG in child.data.tags:
                by_config[child.data.tags[schema.CONFIG]].append(child)
        searched: list[str] = []
        complete, stopped, partial = [], [], 0
        for key, members in sorted(by_config.items()):
            searched = searched or schema.swept_names(members[0].data.tags)
            values = {n: members[0].data.params.get(n, "?") for n in searched}
            scores: dict[str, list[float]] = defaultdict(list)
            if all(m.info.run_id in finished for m in members):
                for m in members:
                    scores[m.data.tags["task"]].append(finished[m.info.run_id].score)
                complete.append(ConfigScore(key, values, group_score_ci(suite, scores, statistic),
                                            len(members)))
            elif any(m.info.run_id in stopped_ids for m in members):
                at = [int(m.data.tags[schema.STOPPED_AT]) for m in members
                      if schema.STOPPED_AT in m.data.tags]
                for m in members:
                    last = _last_score(client, m.info.run_id)
                    if last is not None:
                        scores[m.data.tags["task"]].append(last)
                point = group_score_ci(suite, scores, statistic, reps=1) if scores else (
                    math.nan,) * 3
                stopped.append(ConfigScore(key, values, (point[0], math.nan, math.nan),
                                           len(members), min(at)))
            else:
                partial += 1
        complete.sort(key=lambda c: -c.score[0])
        logscale = {item.partition("=")[0] for item in params.get("space", "").split()
                    if "=loguniform:" in item}
        section = SearchSection(parent.data.tags.get(schema.SWEEP, parent_id),
                                params["search"], params.get("space", ""), statistic,
                                params.get("scheduler", "none"), searched, complete, stopped,
                                partial, seeds=int(params.get("seeds", 0) or 0),
                                logscale=logscale)
        section.figure = _scatter(section, out / f"search_{_safe(section.sweep)}.png")
        sections.append(section)
    return sections


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _number(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _shown(text: str) -> str:
    """A searched value as the table shows it: a float to 4 significant digits (the full value
    is the run's MLflow param), anything else as logged."""
    value = _number(text)
    return text if value is None or value.is_integer() else f"{value:.4g}"


def _position(text: str, *, numeric: bool, categories: list[str]) -> float:
    value = _number(text) if numeric else None
    return value if value is not None else float(categories.index(text))


def _scatter(section: SearchSection, path: Path) -> Path | None:
    """One panel per searched hyperparameter: each configuration's grouped score against its
    value (error bar: ``section.interval``); stopped configurations hollow, at their score when stopped."""
    if not section.searched or not (section.complete or section.stopped):
        return None
    fig, axes = panel_grid(len(section.searched), columns=3)
    for ax, name in zip(axes, section.searched, strict=False):
        texts = [c.values.get(name, "?") for c in section.complete + section.stopped]
        numeric = all(_number(t) is not None for t in texts)
        categories = sorted(set(texts))
        x = partial(_position, numeric=numeric, categories=categories)
        if section.complete:
            xs = [x(c.values.get(name, "?")) for c in section.complete]
            ys = [c.score[0] for c in section.complete]
            errors = [[c.score[0] - c.score[1] for c in section.complete],
                      [c.score[2] - c.score[0] for c in section.complete]]
            ax.errorbar(xs, ys, yerr=errors, fmt="o", capsize=3, color="tab:blue",
                        label=f"ran to the end ({section.interval})")
        if section.stopped:
            ax.scatter([x(c.values.get(name, "?")) for c in section.stopped],
                       [c.score[0] for c in section.stopped], facecolors="none",
                       edgecolors="tab:red", label="stopped early (score then)")
        if not numeric:
            ax.set_xticks(range(len(categories)), categories, fontsize=7)
        elif name in section.logscale:
            ax.set_xscale("log")
        ax.set_xlabel(name, fontsize=8)
        ax.set_ylabel(f"{section.statistic} score", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    fig.suptitle(f"{section.sweep}: score against each searched hyperparameter", fontsize=10)
    return save_figure(fig, path)


def add_search_sections(client: MlflowClient, runs: LoadedRuns, out: Path, markdown: Path,
                        html_path: Path) -> list[SearchSection]:
    """Appends the search sections to a built report's markdown and HTML files."""
    sections = search_sections(client, runs, out)
    if not sections:
        return sections
    with markdown.open("a") as file:
        file.write("\n" + "\n".join(line for s in sections for line in s.markdown()) + "\n")
    page = html_path.read_text()
    body = "".join(part for s in sections for part in s.html())
    end = page.rfind("</body>")
    html_path.write_text(page[:end] + body + page[end:] if end >= 0 else page + body)
    return sections

