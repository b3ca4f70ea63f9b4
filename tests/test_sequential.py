"""``--until-decided``: the sequential rule's error rate with no effect and its power with one,
on simulated campaigns; and rounds of seeds on local 2-core Ray with a constructed score that
decides after one added round, resumed after a crash in that round."""

import csv
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from mlflow import MlflowClient

from sweeps.campaign import _argv
from sweeps.run import main
from tests.test_claims import run
from tracking import schema
from tracking.inference.claims import load_claims
from tracking.inference.rows import build_claims
from tracking.inference.sequential import levels, schedule, sequential_verdicts
from tracking.inference.verdicts import DECIDED

BC_METAWORLD = [c for c in load_claims() if c.id == "bc-metaworld"]


def test_the_plan_and_its_spending():
    assert schedule(3, 10) == [3, 6, 9, 10] and schedule(2, 5) == [2, 3, 4, 5]
    assert schedule(3, 3) == [3] and schedule(5, 10) == [5, 7, 9, 10]
    spent = levels([3, 6, 9, 10])
    # alpha ln(1 + (e - 1) t) at t = 0.3, 0.6, 0.9, 1, by hand
    cumulative = [0.05 * math.log(1 + (math.e - 1) * t) for t in (0.3, 0.6, 0.9, 1.0)]
    assert spent == pytest.approx(np.diff([0.0, *cumulative]))
    assert sum(spent) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="at least --seeds"):
        schedule(5, 3)


def _campaign(rng: np.random.Generator, effect: float, seeds: int = 10) -> list:
    """A task's two settings at ``seeds`` seeds sharing each seed's luck (paired)."""
    luck = rng.normal(0, 10, seeds)
    a = 50 + effect + luck + rng.normal(0, 5, seeds)
    b = 50 + luck + rng.normal(0, 5, seeds)
    return ([run("hammer", "preforl", s, float(a[s])) for s in range(seeds)]
            + [run("hammer", "bc", s, float(b[s])) for s in range(seeds)])


def test_with_no_effect_the_sequential_rule_declares_one_at_most_at_the_nominal_rate():
    """600 campaigns with no true effect: the share that declare one (either way) stays at or
    under 5% within simulation noise (its SE is 0.9%), where testing at 95% at every look, the
    naive way, declares one far more often."""
    rng = np.random.default_rng(11)
    looks = schedule(3, 10)
    sequential = naive = 0
    campaigns = 600
    for _ in range(campaigns):
        runs = _campaign(rng, effect=0.0)
        sequential += any(r.decided for r in sequential_verdicts(runs, looks, BC_METAWORLD))
        naive += any(row.outcome in DECIDED
                     for n in looks for row in build_claims([r for r in runs if r.seed < n],
                                                            BC_METAWORLD).rows)
    assert sequential / campaigns <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / campaigns)
    assert naive / campaigns > 0.08 and naive > 1.5 * sequential


def test_with_an_effect_it_decides_early_and_saves_seeds():
    """A true effect of 1.5 SDs of the paired difference: most campaigns reproduce it, most of
    them before the last look, so the mean seeds spent stay well under the 10 of a fixed plan."""
    rng = np.random.default_rng(5)
    looks = schedule(3, 10)
    decided, seeds = 0, []
    for _ in range(300):
        (row,) = sequential_verdicts(_campaign(rng, effect=1.5 * 5 * math.sqrt(2)), looks,
                                     BC_METAWORLD)
        decided += row.row.outcome == "reproduced"
        seeds.append(row.look.seeds)
    assert decided / 300 > 0.85
    assert np.mean(seeds) < 7.5


def test_a_campaign_sweep_takes_until_decided_and_max_seeds():
    argv = _argv({"suite": "metaworld", "tasks": ["hammer"], "until_decided": True,
                  "max_seeds": 8, "seeds": 3})
    assert argv[-5:] == ["--until-decided", "--seeds", "3", "--max-seeds", "8"]


def test_bad_round_options_fail_before_ray(tmp_path, capsys):
    base = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick",
            "--storage", str(tmp_path / "ray")]
    assert main([*base, "--seeds", "5", "--until-decided", "--max-seeds", "3"]) == 2
    assert "--max-seeds (3) must be at least --seeds (5)" in capsys.readouterr().err
    assert main([*base, "--until-decided", "--search", "random", "--space",
                 "sigma=loguniform:0.005:0.05"]) == 2
    assert "--until-decided adds seeds to a grid's compared settings" in capsys.readouterr().err
    assert not (tmp_path / "ray").exists()


def test_the_dry_run_prints_the_least_and_the_most_trials(tmp_path, capsys):
    assert main(["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick",
                 "--seeds", "3", "--until-decided", "--max-seeds", "10", "--dry-run",
                 "--storage", str(tmp_path / "ray")]) == 0
    out = capsys.readouterr().out
    assert "with --until-decided: at least 6 trials (about" in out
    assert "at most 20 (about" in out


LUCK = [0.0, 5.0, -5.0, 3.0, 1.0]
GAIN = [10.0, 12.0, 11.0, 10.0, 12.0]  # PREFORL - BC per seed: open at 2 seeds, decided at 3
CRASH_MARKER = Path(tempfile.gettempdir()) / "preforl-test-sequential-crash-round-1"


def constructed_score_trainable(trial):
    """A trial that only reports a score: 50 + the seed's luck (+ its gain for PREFORL); a
    trial of round 1 crashes once where the marker file asks it to (Ray's workers started
    before the test, so a file rather than the environment tells them)."""
    from ray import tune

    spec = trial["spec"]
    if spec["tags"].get(schema.ROUND) == "1" and CRASH_MARKER.exists():
        CRASH_MARKER.unlink(missing_ok=True)
        raise RuntimeError("round 1 crashes once")
    score = 50 + LUCK[spec["seed"]] + (GAIN[spec["seed"]] if spec["algo"] == "preforl" else 0)
    tune.report({"step": 1, "history": [{"step": 1, schema.SCORE: score}]})


@pytest.mark.parametrize("crash", [  # the resumed one runs the straight one's checks too: slow
    pytest.param(False, marks=pytest.mark.slow), True], ids=["straight", "resumed"])
def test_until_decided_adds_one_round_and_stops_there(local_ray, tmp_path, capsys, crash):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    storage = tmp_path / "ray"
    argv = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick",
            "--seeds", "2", "--until-decided", "--max-seeds", "5", "--num-cpus", "2",
            "--storage", str(storage), "--tracking-uri", uri, "--experiment", "rounds",
            "--report-dir", str(tmp_path / "report"), "--max-failures", "0"]
    CRASH_MARKER.unlink(missing_ok=True)  # none left by an interrupted earlier run
    if crash:
        CRASH_MARKER.write_text("")
        assert main(argv, trainable=constructed_score_trainable) == 1
        assert "round 1 of --until-decided: 2 trials (seeds 2-2) for 1 open row" in \
            capsys.readouterr().out
        argv.append("--resume")
    assert main(argv, trainable=constructed_score_trainable) == 0
    out = capsys.readouterr().out
    announced = "round 1 of --until-decided: 2 trials (seeds 2-2) for 1 open row"
    assert (announced + ", resumed" if crash else announced + "\n") in out
    assert "round 2" not in out  # decided at look 2: no more seeds
    assert "bc-metaworld | PREFORL vs BC | button-press | look 2 (3 seeds" in out
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("rounds").experiment_id])
    parents = {r.info.run_id: r.data.tags[schema.SWEEP] for r in runs if schema.SWEEP in r.data.tags}
    assert sorted(parents.values()) == ["rounds", "rounds-round1"]  # a parent run a round
    kids = [r for r in runs if schema.TRIAL_KEY in r.data.tags]
    assert {parents[r.data.tags["mlflow.parentRunId"]] for r in kids
            if schema.ROUND in r.data.tags} == {"rounds-round1"}
    finished = [r for r in kids if r.info.status == "FINISHED"]
    assert sorted(r.info.run_name for r in finished) == sorted(
        f"metaworld-button-press-{algo}-seed{s}" for s in range(3) for algo in ("preforl", "bc"))
    added = {r.info.run_name: r.data.tags for r in finished if schema.ROUND in r.data.tags}
    assert set(added) == {"metaworld-button-press-preforl-seed2", "metaworld-button-press-bc-seed2"}
    assert all(t[schema.ROUND] == "1" and t[schema.ASKED_BY] == "bc-metaworld"
               for t in added.values())
    [row] = [r for r in csv.DictReader(open(tmp_path / "report" / "sequential.csv"))
             if r["scope"] == "button-press"]
    assert (row["look"], row["seeds"], row["verdict"], row["open"]) == ("2", "3", "reproduced", "0")
    assert float(row["effect"]) == pytest.approx(11.0)
    # what the rounds cost: 6 trials against a fixed 5-seed design's 10, whose 4 trials not
    # run count at the mean time of their algorithm's finished ones
    took = {algo: [(r.info.end_time - r.info.start_time) / 3.6e6 for r in finished
                   if r.data.tags["algo"] == algo] for algo in ("preforl", "bc")}
    ran = sum(map(sum, took.values()))
    fixed = ran + sum(2 * sum(t) / len(t) for t in took.values())
    design = list(csv.DictReader(open(tmp_path / "report" / "design.csv")))
    assert [(d["design"], d["trials"], d["parallel"]) for d in design] == [
        ("until-decided, looks 2 3 4 5", "6", "2"), ("fixed, 5 seeds", "10", "2")]
    assert float(design[0]["trial_hours"]) == pytest.approx(ran)
    assert float(design[1]["trial_hours"]) == pytest.approx(fixed)
    assert float(design[1]["wall_hours"]) == pytest.approx(fixed / 2)
    assert "ran 6 trials" in out and "runs 10" in out and "4 trials saved" in out
