"""``python -m tracking.calibrate --archive RUNS.jsonl [--archive ...] --seeds 3,5,10 [--json]``

Each interval method's empirical coverage and mean width on campaigns simulated from a real
one (``tracking.inference.calibration``): the archive's runs are restored into a temporary
MLflow store, grouped into the paper's claims' compared pairs, and each pair's model simulated
at every seed count asked for. Prints one line per pair, method, seed count and row kind (per
task, or over tasks); with ``--json``, one object a line with ``pair``, ``method``, ``seeds``,
``row`` (``task`` | ``aggregate``), ``coverage``, ``width``, ``rows`` and ``used`` (true for
the rule the report applies).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from preforl.config import at_least
from preforl.errors import PreforlError
from tracking.archive import restore_experiment
from tracking.inference.calibration import coverage, fit
from tracking.inference.rows import build_claims
from tracking.mlflow_logger import make_client
from tracking.results import load_runs


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tracking.calibrate", description=__doc__.split(
        "\n\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--archive", action="append", required=True, type=Path,
                   help="a sweep's archive (results/NAME/runs/*.jsonl); repeat for more")
    p.add_argument("--seeds", default="3,5,10",
                   help="seeds per setting to simulate, comma-separated (each >= 2)")
    p.add_argument("--campaigns", type=at_least(10), default=2000,
                   help="simulated campaigns per pair and seed count")
    p.add_argument("--seed", type=at_least(0), default=0, help="the simulation's random seed")
    p.add_argument("--json", action="store_true", help="one JSON object a line")
    return p


def _seed_counts(text: str) -> list[int]:
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        counts = []
    if not counts or min(counts) < 2:
        raise PreforlError(f"--seeds must be whole numbers >= 2, comma-separated, got {text!r}")
    return counts


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        seeds = _seed_counts(args.seeds)
        with tempfile.TemporaryDirectory() as folder:
            client = make_client(f"sqlite:///{folder}/mlflow.db")
            names = []
            for path in args.archive:
                if not path.is_file():
                    raise PreforlError(f"--archive {path}: no such file (archives are under "
                                       f"results/NAME/runs/)")
                names.append(restore_experiment(client, path) or path.stem)
            contrasts = build_claims(load_runs(client, names).results).contrasts
    except PreforlError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if not contrasts:
        print("error: no claim of the paper compares runs of these archives", file=sys.stderr)
        return 2
    for contrast in contrasts:
        model = fit(contrast)
        if not args.json:
            print(f"\n{model.name}: {len(model.tasks)} task(s), "
                  f"{'paired' if model.paired else 'unpaired'} by seed")
            print(f"  {'method':<26} {'seeds':>5} {'row':<9} {'coverage':>8} {'width':>7} "
                  f"{'rows':>7}  used")
        for n in seeds:
            for c in coverage(model, n, args.campaigns, args.seed):
                if args.json:
                    print(json.dumps(dataclasses.asdict(c)))
                else:
                    print(f"  {c.method:<26} {c.seeds:>5} {c.row:<9} {c.coverage:>8.3f} "
                          f"{c.width:>7.2f} {c.rows:>7}  {'yes' if c.used else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
