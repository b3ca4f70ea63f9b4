"""docs/extending.md runs as written: its files (the blocks that open with ``# file: PATH``) are
written to an empty folder and its ``bash`` blocks run there, in order, as one script under
``set -euo pipefail``, in a virtual environment over this one's packages (so its ``python -m
pip install -e .`` installs the tutorial's package there, not here). What they printed must hold the lines
of the page's ``text`` blocks that do not depend on training (the dataset, the help, the error);
what they wrote must be what the page says: the run's config and provenance, a sweep's runs in
MLflow with the grid's values and the algorithm's tags, the report naming the success rule."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT, sweep_runs
from tests.test_docs import _split, file_name

PAGE = ROOT / "docs" / "extending.md"
REFERENCE = "lagged_preforl.algorithm:LaggedPreforl"
DATASET = "mountaincar/pump-and-random-v0"
# the openings of the text blocks whose every line is printed as shown (the others show
# trained scores and timings)
PRINTED_AS_SHOWN = (f"{DATASET}: 24 episodes", "hyperparameters of --algo", "  lag ")


def tutorial(folder: Path) -> str:
    """Writes the page's files under ``folder``; returns its bash blocks as one script."""
    commands = []
    for block in _split(PAGE)[1]:
        name = file_name(block)
        if name:
            path = folder / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(block.text.partition("\n")[2] + "\n")
        elif block.lang == "bash":
            commands.append(block.text)
    return "\n".join(commands)


def printed_as_shown() -> list[str]:
    blocks = [block for block in _split(PAGE)[1]
              if block.lang == "text" and block.text.startswith(PRINTED_AS_SHOWN)]
    assert len(blocks) == len(PRINTED_AS_SHOWN), "a block this test checks left the page"
    return [line for block in blocks for line in block.text.splitlines()]


def test_the_tutorial_runs_as_written(tmp_path):
    work, venv = tmp_path / "work", tmp_path / "venv"
    work.mkdir()
    # no pip of its own: ``python -m pip`` is this one's, installing into the venv
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                    str(venv)], check=True)
    script = tutorial(work)
    env = {**os.environ, "PREFORL": str(ROOT), "PATH": f"{venv / 'bin'}:{os.environ['PATH']}",
           "PREFORL_CACHE": str(tmp_path / "cache"), "VIRTUAL_ENV": str(venv)}
    env.pop("PYTHONPATH", None)
    done = subprocess.run(["bash", "-c", f"set -euo pipefail\n{script}"], cwd=work, env=env,
                          capture_output=True, text=True, timeout=1200)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-6000:]
    missing = [line for line in printed_as_shown() if line not in output]
    assert not missing, f"printed otherwise than the page shows: {missing}\n{output[-4000:]}"

    result = json.loads((work / "runs" / "lagged" / "result.json").read_text())
    assert result["config"]["lag"] == 10 and result["algo_path"] == REFERENCE
    assert result["success_rule"] == "return > 50 (success_return)"
    assert len(result["algo_digest"]) == 16

    _, _, kids = sweep_runs(f"sqlite:///{work}/mlflow.db", "lagged-mountaincar")
    for run in kids:
        assert run.info.status == "FINISHED" and "eval/score" in run.data.metrics
        assert run.data.tags["success_rule"] == "return > 50 (success_return)"
    lagged = [run for run in kids if run.data.tags["algo"] == REFERENCE]
    assert sorted(run.data.params["lag"] for run in lagged) == ["2", "20"]
    assert {run.data.tags["algo_path"] for run in lagged} == {REFERENCE}
    (baseline,) = (run for run in kids if run.data.tags["algo"] == "preforl")
    assert "lag" not in baseline.data.params  # the grid's baseline: PREFORL once
    report = (work / "report" / "report.md").read_text()
    assert DATASET in report and "return > 50 (success_return)" in report
