"""Campaigns: a TOML list of sweeps run in order, resumed after a kill, refused when malformed,
and estimated by --dry-run without starting anything."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow import MlflowClient

from sweeps.campaign import load_campaign
from sweeps.run import main
from tests.conftest import driver_env, start_and_stop

ROOT = Path(__file__).resolve().parents[1]
TINY_SET = ('set = { steps = 30, eval_every = 15, hidden = [16, 16], batch_size = 8, k = 20, '
            'window = 40, log_every = 5 }')


def write_campaign(folder: Path, body: str, name: str = "tiny") -> Path:
    path = folder / f"{name}.toml"
    path.write_text(body)
    return path


TINY = f"""
description = "two tiny sweeps"

[defaults]
profile = "quick"
seeds = 1
eval_episodes = 2

[[sweep]]
name = "first"
suite = "metaworld"
tasks = ["button-press"]
algos = ["bc"]
{TINY_SET}

[[sweep]]
name = "second"
suite = "metaworld"
tasks = ["button-press"]
algos = ["preforl"]
grid = {{ sigma = [0.01, 0.05] }}
note = "two noise levels"
{TINY_SET}
"""


def test_the_shipped_campaigns_are_valid():
    for name in ("paper", "cpu"):
        campaign = load_campaign(name)
        assert campaign.sweeps and all(s.experiment.startswith(f"{name}-")
                                       for s in campaign.sweeps)
    assert [s.name for s in load_campaign("cpu").sweeps][:3] == [
        "a-table4-metaworld-state", "b-fig4-sigma", "c-table3-maze2d"]


@pytest.mark.parametrize("edit, fragments", [
    (lambda s: s.replace('description =', 'descripton ='), ["unknown key descripton"]),
    (lambda s: s.replace('algos = ["bc"]', 'algo = ["bc"]'), ["sweep 'first'", "unknown key algo"]),
    (lambda s: s.replace('suite = "metaworld"', 'suite = "atari"', 1),
     ["sweep 'first'", "unknown suite 'atari'"]),
    (lambda s: s.replace('tasks = ["button-press"]', 'tasks = ["dance"]', 1),
     ["sweep 'first'", "key tasks", "unknown task 'dance'"]),
    (lambda s: s.replace('sigma = [0.01, 0.05]', 'sigma = [0.01, -1]'),
     ["sweep 'second'", "sigma must be > 0"]),
    (lambda s: s.replace('seeds = 1', 'seeds = "one"'), ["sweep 'first'", "key seeds"]),
])
def test_a_bad_campaign_file_is_refused_naming_file_sweep_and_key(edit, fragments, tmp_path,
                                                                   capsys):
    path = write_campaign(tmp_path, edit(TINY))
    assert main(["--campaign", str(path), "--storage", str(tmp_path / "ray")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert str(path) in err
    for fragment in fragments:
        assert fragment in err, err
    assert not (tmp_path / "ray").exists()


def test_only_names_sweeps_of_the_campaign(tmp_path, capsys):
    path = write_campaign(tmp_path, TINY)
    assert main(["--campaign", str(path), "--only", "first,third",
                 "--storage", str(tmp_path / "ray")]) == 2
    err = capsys.readouterr().err
    assert f"--only first,third: no sweep third in {path}; its sweeps: first, second" in err
    assert main(["--suite", "metaworld", "--only", "first"]) == 2
    assert "--only picks sweeps of a campaign; pass --campaign NAME too" in capsys.readouterr().err
    assert not (tmp_path / "ray").exists()


def test_dry_run_prints_trials_and_an_estimate_and_starts_nothing(tmp_path, capsys,
                                                                   monkeypatch):
    import ray

    monkeypatch.setenv("PREFORL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    path = write_campaign(tmp_path, TINY)
    argv = ["--campaign", str(path), "--dry-run", "--storage", str(tmp_path / "ray")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "sweep tiny-first: 1 trials, about " in out
    assert "sweep tiny-second: 2 trials, about " in out  # each sweep's share of the estimate
    assert "metaworld-button-press-preforl-sigma=0.05-seed0" in out
    assert "tiny: 3 trials" in out and "estimated wall time on this machine" in out
    # the two sigma trials share a kind (sizes, threads): the second reads the first's probe
    assert ("0 from finished trials of their kind, 0 of kin kinds, 1 from cached probes, "
            "2 probed now") in out
    assert (tmp_path / "cache" / "calibration.json").exists()
    assert not ray.is_initialized() and not (tmp_path / "ray").exists()
    assert not (tmp_path / "datasets").exists()  # no dataset was generated either
    assert main(argv) == 0  # the second estimate reads the cached calibration
    assert "3 from cached probes, 0 probed now" in capsys.readouterr().out


def test_a_resumes_dry_run_counts_only_what_is_left(tmp_path, capsys, monkeypatch):
    """--resume --dry-run: a finished sweep (Ray's campaign state) and the finished trials of
    another (its archive, caught while it ran; no store on this machine, or a server that is
    down) are left out, and the dry run says it counted from the archive alone."""
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

    from sweeps.campaign import CampaignState
    from tracking import schema

    monkeypatch.setenv("PREFORL_CACHE", str(tmp_path / "cache"))
    path = write_campaign(tmp_path, TINY)
    (tmp_path / "ray").mkdir()
    CampaignState(tmp_path / "ray", "tiny").mark_finished("tiny-first")
    done = "metaworld-button-press-preforl-sigma=0.01-seed0"
    lines = [{"format": 1, "experiment": "tiny-second", "complete": False, "tags": {}}]
    for run_id, tags in (("p", {schema.SWEEP: "tiny-second"}),
                         ("c", {schema.TRIAL_KEY: done, MLFLOW_PARENT_RUN_ID: "p"})):
        lines.append({"run_id": run_id, "run_name": run_id, "status": "FINISHED",
                      "start_time": 1, "end_time": 2, "params": {}, "tags": tags,
                      "metrics": {}})
    runs = tmp_path / "report" / "runs"
    runs.mkdir(parents=True)
    (runs / "tiny-second.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    argv = ["--campaign", str(path), "--dry-run", "--storage", str(tmp_path / "ray"),
            "--report-dir", str(tmp_path / "report"),
            "--tracking-uri", f"sqlite:///{tmp_path}/absent.db"]
    assert main([*argv, "--resume"]) == 0
    out = capsys.readouterr().out
    assert "tiny-first" not in out and "sweep tiny-second: 1 trials" in out
    assert "metaworld-button-press-preforl-sigma=0.05-seed0" in out and done not in out
    assert "tiny: 1 trials" in out
    # the store it could not read is said, once, with where it counted instead
    assert out.count("note: no MLflow store at") == 1
    assert f"counted from the archive in {runs} alone" in out
    assert not (tmp_path / "absent.db").exists()  # a dry run creates no store
    down = [*argv[:-1], "http://127.0.0.1:9", "--resume"]  # nothing listens on port 9
    assert main(down) == 0
    out = capsys.readouterr().out
    assert "note: cannot reach the MLflow tracking server at http://127.0.0.1:9" in out
    assert "tiny: 1 trials" in out
    assert main(argv) == 0 and "tiny: 3 trials" in capsys.readouterr().out  # without --resume


def test_the_estimate_uses_what_finished_trials_of_a_kind_took(tmp_path, monkeypatch):
    """Two finished trials' own seconds replace the probe: per step, their training seconds
    over their steps; per episode, their evaluation seconds times the jobs that played them
    over their episodes. The estimate of a trial is then hand-checkable, and no probe runs."""
    from preforl.trainer import Trainer
    from sweeps.cli import parser
    from sweeps.estimate import TRIAL_START_S, calibrate, record_trial
    from sweeps.plan import plan_sweep

    monkeypatch.setenv("PREFORL_CACHE", str(tmp_path / "cache"))
    args = parser().parse_args(["--suite", "metaworld", "--tasks", "button-press", "--algos",
                                "bc", "--seeds", "1", "--profile", "quick", "--set",
                                "steps=300", "eval_every=100", "--eval-episodes", "4",
                                "--dry-run"])
    plan = plan_sweep(args)
    suite, (trial,) = plan.suite, plan.trials
    config = trial.config(suite)
    record_trial(suite, "button-press", config, 1, train_seconds=6.0, steps=300,
                 eval_seconds=3.0, episodes=12, eval_jobs=1)
    record_trial(suite, "button-press", config, 1, train_seconds=2.0, steps=100,
                 eval_seconds=1.0, episodes=4, eval_jobs=2)  # a retried attempt's share
    create = Trainer.create
    monkeypatch.setattr(Trainer, "create", None)  # a probe would fail
    calibration = calibrate(suite, "button-press", config, 1)
    assert calibration.source == "observed"
    assert calibration.step_seconds == pytest.approx(8.0 / 400)
    assert calibration.episode_seconds == pytest.approx((3.0 + 2.0) / 16)
    from sweeps.estimate import estimate_plans

    estimate = estimate_plans([plan], cpus_per_trial=1, eval_workers=0, num_cpus=2)
    # 300 steps x 0.02 s, 3 evaluations x 4 episodes x 0.3125 s, one start-up; 1 trial at a time
    assert estimate.wall_s == pytest.approx((6.0 + 3.75 + TRIAL_START_S) / 2)
    assert estimate.parallel == 2
    assert estimate.sweep_wall(plan.experiment) == "10 s"  # the one sweep's share: all of it
    summary = estimate.summary()
    assert ("1 from finished trials of their kind, 0 of kin kinds, 0 from cached probes, "
            "0 probed now") in summary
    assert "upper bound" not in summary  # what a probe's figure is, not an observed one

    # kin kinds: PREFORL on button-press takes its episodes from BC's there (same task and
    # observations), BC on door-open its steps from BC's on button-press (same sizes), and a
    # task no trial ran its episodes from the suite's tasks that did
    preforl = config.replace(algo="preforl")
    monkeypatch.setattr(Trainer, "create", create)  # its steps: no kin yet, so a probe
    kin = calibrate(suite, "button-press", preforl, 1)
    assert kin.episode_seconds == pytest.approx(5.0 / 16) and kin.source == "measured"
    record_trial(suite, "door-open", preforl, 1, train_seconds=9.0, steps=300,
                 eval_seconds=1.5, episodes=6, eval_jobs=1)
    assert calibrate(suite, "button-press", preforl, 1).step_seconds == pytest.approx(0.03)
    assert calibrate(suite, "button-press", preforl, 1).source == "kin"
    door = calibrate(suite, "door-open", config, 1)
    assert door.source == "kin" and door.step_seconds == pytest.approx(8.0 / 400)
    assert door.episode_seconds == pytest.approx(1.5 / 6)
    hammer = calibrate(suite, "hammer", config, 1)  # no hammer trial: the suite's other tasks
    assert hammer.source == "kin" and hammer.episode_seconds == pytest.approx(6.5 / 22)


def test_the_calibration_cache_tells_cpus_apart_by_model_not_host_name(tmp_path, monkeypatch):
    """Two VMs named alike with one model name over two CPU generations (Zen 3 and Zen 4, as
    lscpu showed this project's machines) get two machine keys; the first processor's block is
    read, and a cpuinfo without a model name gives "" (the key then falls back to platform)."""
    import platform

    from sweeps.estimate import _machine, cpu_model

    def cpuinfo(model: int) -> str:
        def block(processor: int, name: str) -> str:
            return (f"processor\t: {processor}\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\n"
                    f"model\t\t: {model}\nmodel name\t: {name}\nflags\t\t: fpu avx2\n\n")

        return block(0, "AMD EPYC") + block(1, "other")

    assert cpu_model(cpuinfo(1)) == "AMD EPYC family 25 model 1"
    assert cpu_model(cpuinfo(17)) == "AMD EPYC family 25 model 17"
    assert cpu_model("processor\t: 0\nBogoMIPS\t: 50.00\nCPU part\t: 0xd0c\n") == ""
    assert cpu_model("") == ""

    monkeypatch.setattr(platform, "node", lambda: "vm")
    zen3, zen4, arm = tmp_path / "zen3", tmp_path / "zen4", tmp_path / "arm"
    zen3.write_text(cpuinfo(1))
    zen4.write_text(cpuinfo(17))
    arm.write_text("processor\t: 0\nCPU part\t: 0xd0c\n")
    assert _machine(zen3) != _machine(zen4)
    assert "model 1-" in _machine(zen3) and "vm" not in _machine(zen3) + _machine(zen4)
    assert _machine(arm) == _machine(tmp_path / "none")  # no model name, or no file: platform


def _stops_its_driver(config):
    """With a driver to stop, trial 0 reports, then signals it as Ctrl-C would (SIGUSR1: Tune's
    same handler, without pytest's KeyboardInterrupt) and waits to be stopped; without one,
    trial 1 fails and the rest report step 1 (where the stopper ends them) and 2."""
    from ray import tune

    if config["n"] == 1 and not config["driver"]:
        raise RuntimeError("crashed")
    tune.report({"step": 1})
    if config["n"] == 0 and config["driver"]:
        os.kill(config["driver"], signal.SIGUSR1)
        time.sleep(120)
    tune.report({"step": 2})


# "finished" is slow: the default run keeps its two paths in test_search_runs' ASHA sweep (trials
# ended by the stopper, exit 0) and test_sweeps' failing trial (exit 1)
@pytest.mark.parametrize("interrupt", [pytest.param(False, marks=pytest.mark.slow), True],
                         ids=["finished", "interrupted"])
def test_a_sweep_stopped_before_its_trials_ended_is_not_finished(local_ray, tmp_path, interrupt,
                                                                capsys):
    """Tune returns normally after Ctrl-C. ``sweep_exit_code``, the one exit code of grids
    and searches, reads the trials' states Tune saved: some left unended is INTERRUPTED (so a
    campaign stops there instead of marking the sweep finished and starting the next one, as
    campaign cpu did); trials stopped early by the stopper (as ASHA does) count as ended, and
    a failed one makes it 1."""
    from ray import tune

    from sweeps.outcome import INTERRUPTED, sweep_exit_code

    tuner = tune.Tuner(
        tune.with_resources(_stops_its_driver, {"cpu": 1}),
        param_space={"n": tune.grid_search([0, 1, 2, 3]),
                     "driver": os.getpid() if interrupt else 0},
        run_config=tune.RunConfig(name="stopped", storage_path=str(tmp_path),
                                  stop=None if interrupt else {"step": 1}, verbose=0))
    grid = tuner.fit()
    failed = [(str(r.config["n"]), r.error) for r in grid if r.error is not None]
    code = sweep_exit_code(tmp_path / "stopped", failed)
    err = capsys.readouterr().err
    if interrupt:
        assert failed == [] and code == INTERRUPTED == 130
        # trial 0 at least (trials 1-3 may have ended before the signal landed)
        assert re.search(r"sweep stopped stopped with [1-4] of 4 trials unfinished; continue "
                         r"it with --resume", err)
    else:
        assert [name for name, _ in failed] == ["1"] and code == 1
        assert "FAILED 1: RuntimeError: crashed" in err and "unfinished" not in err
        assert all(r.metrics["step"] == 1 for r in grid if r.error is None)


def _trial_runs(uri: str, experiment: str) -> list:
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name(experiment).experiment_id])
    return [r for r in runs if "trial_key" in r.data.tags]


@pytest.mark.slow  # four campaign runs, about 3 min on a loaded 2-core machine
def test_a_killed_campaign_resumes_here_and_on_a_new_machine(tmp_path):
    """The first sweep runs alone (``--only first``); the campaign is SIGKILLed while the
    second runs, after its first trial ended. Here (store and Ray storage kept) ``--resume``
    ends with exactly one finished run per trial. On a new machine (neither kept, only the
    report folder, committed, as it was at the kill) ``--resume`` restores both sweeps' runs
    from the folder's archive, skips the first sweep, and of the second runs only the trial
    that had not finished."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    env = driver_env(tmp_path)
    head, _, tail = TINY.rpartition(TINY_SET)  # the second sweep's trials run long enough
    path = write_campaign(tmp_path, head + TINY_SET.replace("steps = 30", "steps = 120") + tail)
    results = tmp_path / "results"
    argv = [sys.executable, "sweeps/run.py", "--campaign", str(path), "--num-cpus", "1"]
    here = [*argv, "--storage", str(tmp_path / "ray"), "--tracking-uri", uri, "--report-dir",
            str(results)]
    first = subprocess.run([*here, "--only", "first"], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "sweep 2/2 second: not in --only, left for a later run" in first.stdout
    assert sorted(p.name for p in (results / "runs").iterdir()) == ["tiny-first.jsonl"]
    assert "tiny-first" in (results / "report.md").read_text()
    # one trial at a time: the second sweep's archive appears when its first trial ends
    start_and_stop([*here, "--resume"], env, results / "runs", "tiny-second.jsonl")
    committed = tmp_path / "committed"  # the report folder as a commit at the kill kept it
    shutil.copytree(results, committed)
    caught = [json.loads(line) for line in (committed / "runs" / "tiny-second.jsonl")
              .read_text().splitlines()]
    assert caught[0]["complete"] is False
    done = [r["run_name"] for r in caught[1:] if "trial_key" in r["tags"]
            and r["status"] == "FINISHED"]
    assert len(done) == 1
    scores = {r["run_name"]: r["metrics"]["eval/score"][-1][1]
              for r in caught[1:] if r["run_name"] in done}
    again = subprocess.run(here, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "pass --resume" in again.stderr

    resumed = subprocess.run([*here, "--resume"], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "sweep 1/2 first: finished before, skipped" in resumed.stdout
    assert "sweep 2/2 second (2 trials, resumed)\n  why: two noise levels" in resumed.stdout
    names = {e: sorted(r.info.run_name for r in _trial_runs(uri, e) if r.info.status ==
                       "FINISHED") for e in ("tiny-first", "tiny-second")}
    assert names == {"tiny-first": ["metaworld-button-press-bc-seed0"],
                     "tiny-second": ["metaworld-button-press-preforl-sigma=0.01-seed0",
                                     "metaworld-button-press-preforl-sigma=0.05-seed0"]}
    assert all(len(_trial_runs(uri, e)) == len(names[e]) for e in names)
    report = (results / "report.md").read_text()
    assert "tiny-first" in report and "tiny-second" in report

    new_uri = f"sqlite:///{tmp_path}/new-machine.db"
    new = [*argv, "--storage", str(tmp_path / "new-ray"), "--tracking-uri", new_uri,
           "--report-dir", str(committed)]
    again = subprocess.run(new, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "pass --resume" in again.stderr  # the archive is a start
    resumed = subprocess.run([*new, "--resume"], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for experiment in ("tiny-first", "tiny-second"):
        assert f"{experiment} restored into the store from" in resumed.stdout
    assert "sweep 1/2 first: finished before, skipped" in resumed.stdout
    assert ("sweep 2/2 second: 1 of its 2 trials finished before (their runs are in the "
            "store), 1 to run") in resumed.stdout
    assert "sweep 2/2 second (1 trials)" in resumed.stdout
    for experiment, trials in (("tiny-first", 1), ("tiny-second", 2)):
        kids = _trial_runs(new_uri, experiment)
        assert len(kids) == trials and all(r.info.status == "FINISHED" for r in kids)
        if experiment == "tiny-second":  # the restored trial was not trained again
            assert {r.info.run_name: r.data.metrics["eval/score"] for r in kids
                    if r.info.run_name in scores} == scores
    for name in ("tiny-first", "tiny-second"):
        header = json.loads((committed / "runs" / f"{name}.jsonl").read_text().splitlines()[0])
        assert header["complete"] is True
    report = (committed / "report.md").read_text()
    assert "tiny-first" in report and "tiny-second" in report
