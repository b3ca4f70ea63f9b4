"""Trials per hour of one sweep under each resource layout, run one after the other on this
machine: the README's sweep (MetaWorld, quick profile, 8 trials) by default.

    python benchmarks/sweep_layouts.py                       # every layout in LAYOUTS
    python benchmarks/sweep_layouts.py --layouts 1+0 2+0 --json
    python benchmarks/sweep_layouts.py --layouts 1+1 --source ../old-checkout   # another commit

A layout ``C+W`` is ``--cpus-per-trial C --eval-workers W``: on 2 CPUs ``1+1`` is one trial
with an evaluation worker beside it, ``1+0`` two 1-CPU trials side by side each evaluating in
its own process, ``2+0`` one trial with 2 training threads evaluating in its own process. Each
sweep gets a fresh MLflow store and Ray storage under ``--workdir`` (datasets are shared: make
them first, e.g. by one plain sweep, so no layout pays for them). Prints, per layout, the
command's wall time (Ray start to report), trials per hour on it, and the Ray-side figures of
``benchmarks/campaign_throughput.py`` (compute time, overhead). ``--source`` runs another
checkout's ``sweeps/run.py`` (with that checkout first on ``PYTHONPATH``) to time a baseline
side by side. Also prints the 1-minute load average before each sweep: only compare figures
measured on an idle machine, in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.campaign_throughput import summary  # noqa: E402

LAYOUTS = ("1+1", "1+0", "2+0")
README_SWEEP = ["--suite", "metaworld", "--profile", "quick"]


def run_layout(layout: str, source: Path, workdir: Path, sweep: list[str]) -> dict[str, Any]:
    cpus, workers = layout.split("+")
    folder = workdir / f"{source.name}-{layout}"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    command = [sys.executable, str(source / "sweeps" / "run.py"), *sweep,
               "--cpus-per-trial", cpus, "--eval-workers", workers,
               "--tracking-uri", f"sqlite:///{folder / 'mlflow.db'}",
               "--storage", str(folder / "ray"), "--experiment", "layout"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(source), *filter(None, [os.environ.get("PYTHONPATH")])])}
    load = os.getloadavg()[0]
    started = time.time()
    with open(folder / "sweep.log", "w") as log:
        subprocess.run(command, cwd=source, env=env, stdout=log, stderr=subprocess.STDOUT,
                       check=True)
    wall = time.time() - started
    figures = summary([folder / "ray" / "layout"])
    return {"layout": layout, "source": str(source), "load_before": load, "command_wall_s": wall,
            "trials_per_hour": 3600 * figures["trials_finished"] / wall,
            **{f"ray_{name}": value for name, value in figures.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", nargs="+", default=list(LAYOUTS), metavar="C+W")
    parser.add_argument("--source", type=Path, default=ROOT, help="checkout to run")
    parser.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "layouts")
    parser.add_argument("--sweep", nargs=argparse.REMAINDER, default=README_SWEEP,
                        help="sweeps/run.py options (last; default: the README's sweep)")
    parser.add_argument("--json", action="store_true", help="one JSON list on the last line")
    args = parser.parse_args()
    rows = []
    for layout in args.layouts:
        row = run_layout(layout, args.source.resolve(), args.workdir, args.sweep)
        rows.append(row)
        print(f"{layout:>4} ({Path(row['source']).name}): {row['command_wall_s'] / 60:.1f} min, "
              f"{row['trials_per_hour']:.1f} trials/h, compute {row['ray_compute_s']:.0f} s, "
              f"overhead {100 * row['ray_overhead']:.1f}% at {row['ray_concurrency']} at once "
              f"(load before {row['load_before']:.2f})", flush=True)
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
