"""What a sweep says about itself: its first line (its trials and the wall time they should
take), its MLflow parent run's description, the trial table's columns while it runs, the
results table it prints at the end with what the table means, and its report (written, and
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
from sweeps.plan import SweepPlan
from sweeps.space import TrialSpec
from tracking import schema
from tracking.tables import mean_std

if TYPE_CHECKING:
    from sweeps.mlflow_callback import MlflowSweepCallback

__all__ = ["CAMPAIGN_RESULTS", "TABLE_METRICS", "CampaignContext", "format_table",
           "rebuild_command", "start_line", "sweep_callback", "sweep_description",
           "table_notes", "table_parameters", "write_report"]

# the campaign's report, where the quick profile's comparisons are made at scale
CAMPAIGN_RESULTS = Path(__file__).resolve().parents[1] / "results" / "cpu" / "README.md"
# the calibration sources of sweeps/estimate.py, as the first line names them
_SOURCES = {"observed": "finished trials of their kind", "kin": "finished trials of kin kinds",
            "cached": "cached probes"}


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


def table_notes(rows: list[tuple[TrialSpec, dict[str, Any], Any]], suite: str) -> list[str]:
    """What ``format_table``'s table means, printed under it: what a cell is, and each task
    where every finished run scored within ``BOUND_MARGIN`` of the score's bound (on the
    claims' scale, ``tracking/inference/scales.py``), where the table cannot tell the
    settings apart (the claims give no verdict there: ``tracking/inference/verdicts.py``)."""
    from tracking.inference.scales import scale_of
    from tracking.inference.verdicts import BOUND_MARGIN

    scale = scale_of(suite)
    scores: dict[str, list[float]] = defaultdict(list)
    for spec, metrics, error in rows:
        if error is None and metrics.get(schema.SCORE) is not None:
            scores[spec.task] += scale.normalize(spec.task, [float(metrics[schema.SCORE])])
    low, high = scale.bounds
    at_bound = {"maximum": (high, [task for task, values in scores.items() if high is not None
                                   and min(values) >= high - BOUND_MARGIN]),
                "minimum": (low, [task for task, values in scores.items() if low is not None
                                  and max(values) <= low + BOUND_MARGIN])}
    notes = [f"Each cell: the final {schema.SCORE} of a setting's trials, mean ± std over its "
             f"seeds; seeds: the trials that finished / all."]
    pointer = (f"; the comparisons that do are the campaign's, in {CAMPAIGN_RESULTS}"
               if suite in _campaign_suites() else "")
    for name, (bound, tasks) in at_bound.items():
        if tasks:
            notes.append(
                f"{', '.join(sorted(tasks))}: every run scored within {BOUND_MARGIN:g} points of "
                f"the score's {name} {bound:g}, so {'these tasks tell' if len(tasks) > 1 else 'it tells'}"
                f" nothing about which setting is better (the claims give no verdict at a "
                f"bound){pointer}")
    return notes


def _campaign_suites() -> set[str]:
    """The suites campaign ``cpu`` (``CAMPAIGN_RESULTS``) has sweeps of."""
    from sweeps.campaign import load_campaign

    return {sweep.suite for sweep in load_campaign("cpu").sweeps}


def start_line(plan: SweepPlan, args: argparse.Namespace, cpus: int) -> str:
    """The sweep's first line: its trials and the wall time they should take on ``cpus`` CPUs,
    as ``--dry-run`` estimates it (``sweeps/estimate.py``) but from what this machine knows
    already (finished trials, cached probes): a kind of trial it knows nothing of would need
    a probe, seconds each before the first trial starts, so then the line has no estimate and
    says how to get one."""
    from sweeps.estimate import NotCalibrated, estimate_plans, hours_text

    count = len(plan.trials)
    head = f"sweep {plan.state_name}: {count} trial{'s' if count != 1 else ''}"
    try:
        estimate = estimate_plans([plan], cpus_per_trial=args.cpus_per_trial,
                                  eval_workers=args.eval_workers, num_cpus=cpus, measure=False)
    except NotCalibrated:
        return (f"{head}; no time estimate: a kind of its trials has neither run nor been "
                f"probed on this machine (the same command with --dry-run probes it)")
    sources = ", ".join(f"{n} from {_SOURCES[name]}" for name, n in estimate.sources.items())
    return (f"{head}, {min(estimate.parallel, count)} at a time: about "
            f"{hours_text(estimate.wall_s)} "
            f"{'for all of them, those finished before included ' if args.resume else ''}"
            f"(estimated on this machine: {sources})")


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
