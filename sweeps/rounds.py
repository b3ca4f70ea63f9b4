"""``--until-decided``: which trials the next round adds, and the sweep's sequential verdicts.

After the sweep's own seeds (look 1), each round adds the seeds of the next look
(``tracking.inference.sequential.schedule``) to the trials of the settings an open row
compares: its tasks, and the sweep's trials whose algorithm and hyperparameters are one of the
row's two sides. A decided row, or one with no verdict possible (ceiling, floor, no spread),
adds nothing. Each added trial's run is tagged with its round and the claims that asked for it
(``tracking.schema.ROUND``, ``ASKED_BY``); its Ray state is the round's own
(``SweepPlan.state_name``), its runs go to the sweep's MLflow experiment, so the sweep's report
reads every round.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from preforl.suites import Suite
from sweeps.space import TrialSpec
from tracking import schema
from tracking.inference.claims import same_value
from tracking.inference.sequential import SequentialRow
from tracking.mlflow_logger import param_text

__all__ = ["added_trials", "sequential_table", "write_sequential_csv"]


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
