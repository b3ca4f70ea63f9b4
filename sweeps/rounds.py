"""``--until-decided``: the rounds after a sweep's trials, which trials each adds, and the
sweep's sequential verdicts.

After the sweep's own seeds (look 1), each round adds the seeds of the next look
(``tracking.inference.sequential.schedule``) to the trials of the settings an open row
compares: its tasks, and the sweep's trials whose algorithm and hyperparameters are one of the
row's two sides. A decided row, or one with no verdict possible (ceiling, floor, no spread),
adds nothing. Each added trial's run is tagged with its round and the claims that asked for it
(``tracking.schema.ROUND``, ``ASKED_BY``); its Ray state is the round's own
(``SweepPlan.state_name``), its runs go to the sweep's MLflow experiment, so the sweep's report
reads every round. At the end the sweep prints what its rounds cost against a fixed design that
runs every setting at ``--max-seeds`` (``design_cost``).
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from preforl.errors import ConfigError
from preforl.suites import Suite
from sweeps.estimate import hours_text, trials_at_a_time
from sweeps.space import DEFAULT_SEEDS, TrialSpec
from tracking import schema
from tracking.archive import finished_trials
from tracking.inference.claims import same_value
from tracking.inference.sequential import SequentialRow, schedule, sequential_verdicts
from tracking.mlflow_logger import experiment_id, make_client, param_text, search_all_runs
from tracking.results import load_runs

if TYPE_CHECKING:
    from mlflow import MlflowClient

    from sweeps.plan import SweepPlan

__all__ = ["DesignCost", "added_trials", "design_cost", "looks_of", "run_rounds", "sequential_table",
           "write_design_csv", "write_sequential_csv"]

TuneRound = Callable[[argparse.Namespace, "SweepPlan"], int]  # run.py's _tune for a round


def looks_of(args: argparse.Namespace) -> list[int]:
    """The sweep's looks (``tracking.inference.sequential.schedule``) from its options."""
    first = DEFAULT_SEEDS[args.profile] if args.seeds is None else args.seeds
    try:
        return schedule(first, args.max_seeds)
    except ValueError as error:
        raise ConfigError(f"--until-decided: {error}") from None


def run_rounds(args: argparse.Namespace, plan: SweepPlan, storage: Path, report_dir: Path,
               tracking_uri: str, tune_round: TuneRound) -> int:
    """After the sweep's own trials: a round of seeds at a time for the settings whose
    verdict is still open, until none is or the last look; a resumed sweep goes on with the
    round it stopped in. Ends with the sequential verdicts, printed and in ``sequential.csv``."""
    looks = looks_of(args)
    client = make_client(tracking_uri)
    for number in range(1, len(looks)):
        rows = sequential_verdicts(load_runs(client, [plan.experiment]).results, looks)
        asking = [r for r in rows if r.open and r.look.number == number]
        trials = added_trials(plan.suite, plan.most, asking, range(looks[number - 1],
                                                                   looks[number]), number)
        if not trials:
            break
        added = replace(plan, trials=trials, round=number)
        resume = (storage / added.state_name).exists()
        if not resume:  # a round restored from an archive keeps its finished trials
            done = finished_trials(client, plan.experiment)
            added = replace(added, trials=[t for t in trials if t.key not in done])
        print(f"round {number} of --until-decided: {len(trials)} trials (seeds "
              f"{looks[number - 1]}-{looks[number] - 1}) for {len(asking)} open row"
              f"{'s' if len(asking) != 1 else ''}{', resumed' if resume else ''}", flush=True)
        code = tune_round(argparse.Namespace(**{**vars(args), "resume": resume}), added)
        if code != 0:
            return code
    rows = sequential_verdicts(load_runs(client, [plan.experiment]).results, looks)
    print(sequential_table(rows))
    write_sequential_csv(rows, report_dir / "sequential.csv")
    parallel = trials_at_a_time(args.num_cpus, args.cpus_per_trial, args.eval_workers)
    cost = design_cost(client, plan, looks)
    print(cost.summary(parallel))
    write_design_csv(cost, parallel, report_dir / "design.csv")
    return 0


@dataclass(frozen=True)
class DesignCost:
    """What a sweep's rounds ran against a fixed design of every setting at the last look."""

    looks: tuple[int, ...]
    trials: int  # the sweep's finished trials, every round
    trial_s: float  # their trial time: each run's MLflow start to end, summed
    fixed_trials: int  # the fixed design's: every trial of the plan at --max-seeds
    fixed_trial_s: float  # the finished trials' time, plus each other at its kind's mean

    def summary(self, parallel: int) -> str:
        saved = self.fixed_trials - self.trials
        return (f"--until-decided (looks at {', '.join(map(str, self.looks))} seeds) ran "
                f"{self.trials} trials, {hours_text(self.trial_s)} of trial time "
                f"({hours_text(self.trial_s / parallel)} at {parallel} at a time); a fixed design "
                f"of {self.looks[-1]} seeds a setting runs {self.fixed_trials}, about "
                f"{hours_text(self.fixed_trial_s)} ({hours_text(self.fixed_trial_s / parallel)}): "
                f"{saved} trials saved")


def design_cost(client: MlflowClient, plan: SweepPlan, looks: Sequence[int]) -> DesignCost:
    """``DesignCost`` of the sweep's finished trials (restored ones keep their times); a trial
    the rounds did not run is counted at the mean time of the finished trials of its task and
    algorithm (of all of them where its kind has none)."""
    seconds: dict[str, float] = {}
    kinds: dict[tuple[str, str], list[float]] = defaultdict(list)
    for run in search_all_runs(client, [experiment_id(client, plan.experiment)]):
        tags, info = run.data.tags, run.info
        if info.status != "FINISHED" or schema.TRIAL_KEY not in tags or info.end_time is None:
            continue
        took = (info.end_time - info.start_time) / 1000
        seconds[tags[schema.TRIAL_KEY]] = took
        kinds[tags["task"], tags["algo"]].append(took)
    overall = sum(seconds.values()) / len(seconds) if seconds else 0.0
    fixed = sum(seconds[t.key] if t.key in seconds else _mean(kinds.get((t.task, t.algo)), overall)
                for t in plan.most)
    return DesignCost(tuple(looks), len(seconds), sum(seconds.values()), len(plan.most), fixed)


def write_design_csv(cost: DesignCost, parallel: int, path: Path) -> Path:
    with path.open("w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(["design", "trials", "trial_hours", "wall_hours", "parallel"])
        for name, trials, trial_s in (
                (f"until-decided, looks {' '.join(map(str, cost.looks))}", cost.trials, cost.trial_s),
                (f"fixed, {cost.looks[-1]} seeds", cost.fixed_trials, cost.fixed_trial_s)):
            writer.writerow([name, trials, repr(trial_s / 3600), repr(trial_s / 3600 / parallel),
                             parallel])
    return path


def _mean(values: list[float] | None, default: float) -> float:
    return sum(values) / len(values) if values else default


def added_trials(suite: Suite, candidates: Sequence[TrialSpec], rows: Sequence[SequentialRow],
                 seeds: range, number: int) -> list[TrialSpec]:
    """Of ``candidates`` (the sweep's trials at the next look's seeds), those of ``seeds`` that
    an open row asks for, tagged with the round ``number`` and the claims that asked."""
    asking: dict[str, set[str]] = defaultdict(set)
    for candidate in candidates:
        if candidate.seed not in seeds:
            continue
        params = {name: param_text(value)
                  for name, value in candidate.config(suite).to_params().items()}
        for row in rows:
            if row.open and candidate.task in row.row.tasks and _on_a_side(row, candidate, params):
                asking[candidate.key].add(row.row.claim.id)
    return [replace(t, tags={**t.tags, schema.ROUND: str(number),
                             schema.ASKED_BY: ",".join(sorted(asking[t.key]))})
            for t in candidates if t.key in asking]


def _on_a_side(row: SequentialRow, trial: TrialSpec, params: dict[str, str]) -> bool:
    claim = row.row.claim
    for values in row.row.sides:
        for value in values:
            wanted = claim.parts(value)
            if all(same_value(trial.algo if name == "algo" else params.get(name, ""), v)
                   for name, v in wanted.items()):
                return True
    return False


def sequential_table(rows: Sequence[SequentialRow]) -> str:
    """The sweep's sequential verdicts, one line a row."""
    lines = ["sequential verdicts (alpha spent by look; tracking/inference/sequential.py):"]
    for r in sorted(rows, key=lambda r: (r.row.claim.id, r.row.comparison, r.row.scope)):
        e = r.row.effect
        effect = "" if e is None else f"{e.point:+.1f} [{e.low:+.1f}, {e.high:+.1f}]"
        lines.append(f"  {r.row.claim.id} | {r.row.comparison} | {r.row.scope} | look "
                     f"{r.look.number} ({r.look.seeds} seeds, alpha {r.look.level:.4f}) | "
                     f"{effect} | {r.row.outcome}{' (open)' if r.open else ''}")
    return "\n".join(lines)


def write_sequential_csv(rows: Sequence[SequentialRow], path: Path) -> Path:
    with path.open("w", newline="") as file:
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(["claim", "comparison", "scope", "setting", "look", "seeds", "alpha",
                         "effect", "low", "high", "verdict", "open"])
        for r in rows:
            e = r.row.effect
            writer.writerow([r.row.claim.id, r.row.comparison, r.row.scope, r.row.setting,
                             r.look.number, r.look.seeds, repr(r.look.level),
                             *(("", "", "") if e is None else (repr(e.point), repr(e.low),
                                                               repr(e.high))),
                             r.row.outcome, int(r.open)])
    return path
