"""What a sweep says about itself: its MLflow parent run's description, the trial table's
columns while it runs, the results table it prints at the end, and its report (written, and
the command that rebuilds it)."""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from preforl.errors import PreforlError
from sweeps.space import TrialSpec
from tracking import schema
from tracking.tables import mean_std

if TYPE_CHECKING:
    from sweeps.mlflow_callback import MlflowSweepCallback
    from sweeps.run import SweepPlan

__all__ = ["TABLE_METRICS", "CampaignContext", "format_table", "rebuild_command",
           "sweep_callback", "sweep_description", "table_parameters", "write_report"]


@dataclass(frozen=True)
class CampaignContext:
    """The campaign a sweep runs in: its name, its experiments, its report folder, and the
    campaign file's note on why this sweep is there."""

    name: str
    experiments: list[str]
    report_dir: Path
    note: str = ""


def sweep_callback(args: argparse.Namespace, plan: SweepPlan, storage: Path, report_dir: Path,
                   tracking_uri: str, campaign: CampaignContext | None = None
                   ) -> MlflowSweepCallback:
    """The callback that logs the sweep to MLflow: its parent run (the sweep's settings as
    params, ``sweep_description`` as its description) and one child run per trial."""
    from sweeps.mlflow_callback import MlflowSweepCallback
    from tracking.archive import archive_folder

    trials = plan.trials
    return MlflowSweepCallback(tracking_uri, plan.experiment, plan.state_name, {
        "suite": plan.suite.name, "ablation": args.ablation, "profile": args.profile,
        "trials": len(trials), "algos": ",".join(sorted({t.algo for t in trials})),
        "tasks": ",".join(sorted({t.task for t in trials})), "storage": str(storage)},
        description=sweep_description(plan, args, report_dir, tracking_uri, campaign),
        archive=archive_folder(campaign.report_dir) if campaign is not None else None)


def sweep_description(plan: SweepPlan, args: argparse.Namespace, report_dir: Path,
                      tracking_uri: str, campaign: CampaignContext | None = None
                      ) -> str:
    """The sweep's parent run's description (markdown, shown on its page in the MLflow UI):
    what the sweep is, where its trials and its report are, and how to rebuild the report."""
    trials = plan.trials
    algos = ", ".join(sorted({t.algo for t in trials}))
    tasks = ", ".join(sorted({t.task for t in trials}))
    swept = ", ".join(sorted({name for t in trials for name in t.swept}))
    count = f"{len(trials)} trial{'s' if len(trials) != 1 else ''}"
    lines = [
        f"Sweep `{plan.experiment}`: {count} of {algos} on {plan.suite.name} ({tasks}), profile "
        f"`{args.profile}`, ablation `{args.ablation}`{f', sweeping {swept}' if swept else ''}. "
        f"One child run per trial, named from suite, task, algo, swept values and seed; this "
        f"run holds the sweep's settings as params.",
        "",
        f"Report (written when the sweep ends, also in this run's artifacts, "
        f"`{schema.ARTIFACT_REPORT}/`): `{report_dir / 'report.html'}` and `report.md` beside "
        f"it. Rebuild it with",
        "",
        f"    {rebuild_command(tracking_uri, [plan.experiment], report_dir)}",
    ]
    if campaign is not None:
        lines += ["", f"Part of campaign `{campaign.name}`, whose report over all its sweeps is "
                      f"`{campaign.report_dir / 'report.html'}`; rebuild it with", "",
                  f"    {rebuild_command(tracking_uri, campaign.experiments, campaign.report_dir)}"]
        if campaign.note:
            lines += ["", f"Why this sweep (the campaign file's note): {campaign.note}"]
    return "\n".join(lines)


# The trial table's metric columns: result key -> header.
TABLE_METRICS = {"step": "step", "eval/score": "score", "train/pair_weight": "pair weight",
                 "train/loss": "loss"}


def table_parameters(trials: list[TrialSpec]) -> dict[str, str]:
    """The trial table's parameter columns: what tells the trials apart (config key ->
    header), the swept values included."""
    swept = sorted({name for trial in trials for name in trial.swept})
    return {"spec/task": "task", "spec/algo": "algo",
            **{f"spec/swept/{name}": name for name in swept}, "spec/seed": "seed"}


def format_table(rows: list[tuple[TrialSpec, dict[str, Any], Any]]) -> str:
    """Markdown table: eval/score mean ± std over seeds per task, algo and swept values."""
    groups: dict[tuple, list[float]] = defaultdict(list)
    for spec, metrics, error in rows:
        setting = ", ".join(f"{k}={v}" for k, v in spec.swept.items())
        score = metrics.get(schema.SCORE)
        groups[(spec.task, spec.algo, setting)].append(
            math.nan if error is not None or score is None else float(score))
    lines = ["| task | algo | setting | eval/score (mean ± std) | seeds |", "|---|---|---|---|---|"]
    for (task, algo, setting), scores in sorted(groups.items()):
        done = [s for s in scores if not math.isnan(s)]
        cell = "{:.1f} ± {:.1f}".format(*mean_std(done)) if done else "—"
        lines.append(f"| {task} | {algo} | {setting or '-'} | {cell} | {len(done)}/{len(scores)} |")
    return "\n".join(lines)


def write_report(tracking_uri: str, experiments: list[str], out: Path) -> None:
    """The paper's tables and figures for these sweeps (also logged to their parent runs)."""
    from tracking.report import build_report

    try:
        report = build_report(tracking_uri, experiments, out)
    except PreforlError as error:
        print(f"report not built: {error}", file=sys.stderr)
        return
    print(f"Report: {report.markdown} and {report.html}\n  rebuild: "
          f"{rebuild_command(tracking_uri, experiments, out)}")


def rebuild_command(tracking_uri: str, experiments: list[str], out: Path) -> str:
    """The command that rebuilds these sweeps' report in ``out``."""
    names = " ".join(f"--experiment {name}" for name in experiments)
    return f"python -m tracking.report --tracking-uri {tracking_uri} {names} --out {out}"
