"""Throughput of sweeps already run: trials per hour, and the campaign's wall time against the
sum of its trials' own compute time (training + evaluation seconds each trial reported).

    python benchmarks/campaign_throughput.py runs/ray/EXPERIMENT [runs/ray/EXPERIMENT2 ...]
    python benchmarks/campaign_throughput.py ~/.cache/preforl-campaign/cpu/ray/cpu-* --json

Reads each trial folder's ``result.json`` (one line per report). Overhead = 1 - compute /
(active wall x concurrency), where concurrency is the most trials that ran at once and the
active wall is the wall time less the stops: spans longer than ``STOP_GAP_S`` in which no
trial was running (a trial's reports more than that apart count as not running between them:
a campaign stopped and resumed later); a trial's own overhead (start-up, dataset load,
checkpoints, reporting) is its run time minus its compute. A trial is counted as finished
when it reported its last step (``step`` = its config's ``steps``; a search trial, whose
steps its profile sets, when it reached the longest trial's step: trials a scheduler stopped
early are not finished). A search trial's compute is the sum over its members (its seeds).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

STOP_GAP_S = 600.0  # a trial silent this long between two reports was stopped, not slow


@dataclass(frozen=True)
class TrialTimes:
    name: str
    start: float  # epoch seconds of the first report minus that report's own duration
    end: float  # epoch seconds of the last report
    compute: float  # sum of train_seconds + eval_seconds over its reports (and members)
    run: float  # Tune's time_total_s at the last report (retries add theirs)
    step: int  # its last report's step
    steps: int | None  # its budget (config steps), None where the profile sets it (searches)
    # when it was running: its reports' spans, joined where the gap between them is short
    spans: tuple[tuple[float, float], ...] = ()


def _compute(report: dict) -> float:
    """A report's training + evaluation seconds: a search trial's are its members' sum."""
    parts = list(report.get("members", {}).values()) or [report]
    return sum(part.get("train_seconds", 0.0) + part.get("eval_seconds", 0.0) for part in parts)


def trial_times(folder: Path) -> TrialTimes | None:
    lines = [json.loads(line) for line in (folder / "result.json").read_text().splitlines()
             if line.strip()] if (folder / "result.json").exists() else []
    if not lines:
        return None
    spec = lines[-1]["config"].get("spec", {})
    steps = int(spec.get("values", {}).get("steps", 0) or 0) or None
    return TrialTimes(folder.name, lines[0]["timestamp"] - lines[0]["time_this_iter_s"],
                      lines[-1]["timestamp"], sum(_compute(r) for r in lines),
                      lines[-1]["time_total_s"], int(lines[-1]["step"]), steps,
                      running_spans(lines))


def running_spans(reports: list[dict]) -> tuple[tuple[float, float], ...]:
    """A trial's reports as the spans it was running: each report covers its own iteration
    (``time_this_iter_s`` up to its ``timestamp``), and the gap to the next report is bridged
    unless it is longer than ``STOP_GAP_S`` (the trial was stopped there)."""
    spans: list[list[float]] = []
    for report in reports:
        start, end = report["timestamp"] - report["time_this_iter_s"], report["timestamp"]
        if spans and start - spans[-1][1] <= STOP_GAP_S:
            spans[-1][1] = max(spans[-1][1], end)
        else:
            spans.append([start, end])
    return tuple((a, b) for a, b in spans)


def stopped_time(trials: list[TrialTimes]) -> float:
    """Seconds of the spans longer than ``STOP_GAP_S`` in which no trial was running (the
    gaps between the union of their spans); shorter ones (trials starting) are overhead."""
    stopped, reach = 0.0, None
    for start, end in sorted(span for t in trials for span in t.spans):
        if reach is not None and start - reach > STOP_GAP_S:
            stopped += start - reach
        reach = end if reach is None else max(reach, end)
    return stopped


def concurrency(trials: list[TrialTimes]) -> int:
    """The most trials running at once. Report timestamps are whole seconds, so a trial that
    starts in its process within a second of the previous one's last report (a reused
    process) does not count as running beside it."""
    events = sorted([(t.start, 1) for t in trials] + [(t.end - 1.0, -1) for t in trials])
    running = most = 0
    for _, change in events:
        running += change
        most = max(most, running)
    return most


def summary(experiments: list[Path]) -> dict[str, float]:
    trials = [t for folder in experiments for sub in sorted(folder.iterdir()) if sub.is_dir()
              for t in [trial_times(sub)] if t is not None]
    if not trials:
        raise SystemExit("no trial has reported yet")
    budget = max(t.step for t in trials)  # where no trial says its own: the longest one's
    finished = [t for t in trials if t.step >= (t.steps or budget)]
    wall = max(t.end for t in trials) - min(t.start for t in trials)
    active = wall - stopped_time(trials)
    parallel = concurrency(trials)
    compute = sum(t.compute for t in trials)
    return {"trials_reported": len(trials), "trials_finished": len(finished),
            "wall_s": wall, "stopped_s": wall - active, "concurrency": parallel,
            "compute_s": compute,
            "trials_per_hour": 3600 * len(finished) / active if active else 0.0,
            "overhead": 1 - compute / (active * parallel) if active else 0.0,
            "mean_trial_run_s": sum(t.run for t in finished) / max(len(finished), 1),
            "mean_trial_compute_s": sum(t.compute for t in finished) / max(len(finished), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("experiments", nargs="+", type=Path, help="Ray storage experiment folders")
    parser.add_argument("--json", action="store_true", help="one JSON object on the last line")
    args = parser.parse_args()
    figures = summary(args.experiments)
    for name, value in figures.items():
        print(f"{name:>22}: {value:.3f}" if isinstance(value, float) else f"{name:>22}: {value}")
    if args.json:
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
