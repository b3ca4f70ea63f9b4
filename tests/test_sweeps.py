"""The sweep service on local 2-core Ray with a sqlite MLflow store in a temp dir."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from preforl.errors import ConfigError
from preforl.suites import get_suite
from sweeps.outcome import INTERRUPTED
from sweeps.run import main
from sweeps.space import expand_trials, parse_grids
from tests.conftest import start_and_stop, sweep_runs

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick",
        "--set", "steps=20", "--set", "eval_every=10", "--set", "hidden=16,16",
        "--set", "batch_size=8", "--set", "k=20", "--set", "window=40", "--set", "log_every=5",
        "--eval-episodes", "2"]
LOCAL = [*TINY, "--num-cpus", "2", "--eval-workers", "1"]  # a trial and its evaluation task


# -- search spaces ----------------------------------------------------------------------------
def test_ablation_grids_cross_tasks_algos_and_seeds():
    suite = get_suite("metaworld")
    trials = expand_trials(suite, tasks=["door-open", "hammer"], algos=["preforl", "bc"], seeds=3,
                           profile="quick", ablation="sigma", overrides={}, grids={})
    assert len(trials) == 2 * 2 * 6 * 3
    assert len({t.key for t in trials}) == len(trials)
    assert trials[0].key == "metaworld-door-open-preforl-sigma=0.005-seed0"
    assert {t.values["sigma"] for t in trials} == {0.005, 0.01, 0.02, 0.03, 0.05, 0.08}
    k = expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="paper",
                      ablation="k", overrides={}, grids={})
    assert [(t.values["k"], t.values["window"]) for t in k] == [(20, 200), (50, 200), (100, 200),
                                                               (150, 200)]
    assert "window" not in k[0].swept  # fixed at 200, not part of the name
    ratio = expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="quick",
                          ablation="ratio", overrides={}, grids=parse_grids(["alpha=0.1,1"]))
    assert len(ratio) == 8 and ratio[-1].key.endswith("ratio=inf-alpha=1-seed0")


def test_grid_and_set_values_are_validated_before_anything_runs():
    suite = get_suite("metaworld")
    with pytest.raises(ConfigError, match="lam must be in"):
        expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="quick",
                      ablation="none", overrides={}, grids=parse_grids(["lam=0.5,2"]))
    with pytest.raises(ConfigError, match="both swept and fixed"):
        expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="quick",
                      ablation="lambda", overrides={"lam": "0.5"}, grids={})


def test_missing_published_datasets_fail_before_ray_starts(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    assert main(["--suite", "adroit", "--tasks", "pen-human,door-expert",
                 "--storage", str(tmp_path / "ray")]) == 2
    err = capsys.readouterr().err
    assert "2 Minari dataset(s) of this sweep are not on disk" in err
    assert str(tmp_path / "datasets") in err
    assert ("minari download D4RL/door/expert-v2 && minari download D4RL/pen/human-v2") in err
    assert not (tmp_path / "ray").exists()


def test_unwritable_report_dir_fails_before_ray_starts(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")  # a folder under a file cannot be made, even by root
    assert main(["--suite", "metaworld", "--storage", str(tmp_path / "ray"),
                 "--report-dir", str(blocker / "report")]) == 2
    assert f"cannot create --report-dir {blocker / 'report'}" in capsys.readouterr().err


@pytest.mark.parametrize("argv, fragment", [
    (["--suite", "metaworld", "--tasks", "dance"], "unknown task 'dance'"),
    (["--suite", "metaworld", "--seeds", "0"], "--seeds must be >= 1"),
    (["--suite", "metaworld", "--algos", "dqn"], "unknown algo dqn"),
    (["--suite", "metaworld", "--set", "sigmaa=1"], "unknown hyperparameter sigmaa"),
    (["--suite", "metaworld", "--grid", "seed=1,2"], "seed is set by --seeds, not --set or --grid"),
    (["--suite", "metaworld", "--set", "algo=bc"], "algo is set by --algos, not --set or --grid"),
    (["--suite", "metaworld", "--tracking-uri", "http://127.0.0.1:9"],
     "cannot reach the MLflow tracking server"),
    (["--suite", "metaworld", "--tracking-uri", "./mlruns"],
     "--tracking-uri ./mlruns: MLflow 3 keeps runs in a database or behind a server"),
    (["--suite", "metaworld", "--tracking-uri", "file:///tmp/mlruns"], "use sqlite:///PATH"),
    (["--suite", "metaworld", "--tracking-uri", "foo://bar"], "http(s)://HOST:PORT"),
])
def test_bad_input_fails_before_any_trial(argv, fragment, capsys, tmp_path):
    assert main([*argv, "--storage", str(tmp_path / "ray")]) == 2
    assert fragment in capsys.readouterr().err


@pytest.mark.parametrize("option, value, fragment", [
    ("--cpus-per-trial", "0", "must be >= 1, got 0"), ("--eval-workers", "-1", "must be >= 0"),
    ("--eval-workers", "x", "invalid int value: 'x'"), ("--num-cpus", "0", "must be >= 1"),
    ("--gpus-per-trial", "-1", "must be >= 0"),
    ("--gpus-per-trial", "1.5", "must be at most 1 or a whole number"),
    ("--max-failures", "-2", "must be >= 0"), ("--eval-episodes", "0", "must be >= 1"),
])
def test_bad_resource_counts_fail_before_ray_starts(option, value, fragment, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main(["--suite", "metaworld", option, value, "--storage", str(tmp_path / "ray")])
    assert exit_info.value.code == 2
    assert f"argument {option}: {fragment}" in capsys.readouterr().err
    assert not (tmp_path / "ray").exists()


@pytest.mark.parametrize("argv", [["--suite", "atari"], ["--suite", "metaworld", "--ablation", "x"]])
def test_unknown_suite_or_ablation_lists_choices(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_unreachable_ray_address(tmp_path):
    proc = subprocess.run(
        [sys.executable, "sweeps/run.py", "--suite", "metaworld", "--address", "127.0.0.1:1",
         "--storage", str(tmp_path / "ray"), "--tracking-uri", f"sqlite:///{tmp_path}/m.db"],
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "cannot connect to the Ray cluster at '127.0.0.1:1'" in proc.stderr


class FakeTrial:
    """What the MLflow callback reads of a Tune trial."""

    def __init__(self, spec):
        self.trial_id, self.config = "t0", {"spec": spec.as_dict()}

    def __str__(self):
        return self.config["spec"]["key"]


def test_a_callback_pickled_by_an_older_version_resumes_with_the_new_attributes(tmp_path):
    """``--resume`` unpickles the callback Tune saved at the sweep's start: one saved before
    ``description`` existed (as campaign cpu's first sweep was) still logs, with the default."""
    import pickle

    from sweeps.mlflow_callback import MlflowSweepCallback

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    saved = MlflowSweepCallback(uri, "old", "old", {"suite": "metaworld"}, description="x")
    state = saved.__getstate__()
    del state["description"], state["outage_timeout"]  # what an older version pickled
    old = object.__new__(MlflowSweepCallback)
    old.__dict__.update(state)
    restored = pickle.loads(pickle.dumps(old))
    assert restored.description == "" and restored.outage_timeout == 600.0
    spec = expand_trials(get_suite("metaworld"), tasks=["button-press"], algos=["bc"], seeds=1,
                         profile="quick", ablation="none", overrides={}, grids={})[0]
    restored._log_result(FakeTrial(spec), {"history": [{"step": 5, "train/loss": 0.5}]}, 1000)
    _, parent, kids = sweep_runs(uri, "old")
    assert parent.data.params["suite"] == "metaworld" and len(kids) == 1


def test_a_replayed_report_adds_no_metric_points(tmp_path, caplog):
    """After a killed driver, a resumed trial reports steps its run already holds again (Tune's
    state is older than the MLflow record): one point per metric and step stays."""
    from sweeps.mlflow_callback import MlflowSweepCallback

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    spec = expand_trials(get_suite("metaworld"), tasks=["button-press"], algos=["bc"], seeds=1,
                         profile="quick", ablation="none", overrides={}, grids={})[0]
    first = [{"step": 5, "train/loss": 0.5}, {"step": 10, "train/loss": 0.25, "eval/score": 1.0}]
    MlflowSweepCallback(uri, "replay", "replay", {})._log_result(
        FakeTrial(spec), {"history": first}, timestamp=1000)
    resumed = MlflowSweepCallback(uri, "replay", "replay", {})  # a new driver, --resume
    replay = [*first, {"step": 15, "train/loss": 0.125}]
    resumed._log_result(FakeTrial(spec), {"history": replay}, timestamp=2000)
    resumed._log_result(FakeTrial(spec), {"history": replay}, timestamp=3000)  # and once more
    assert not caplog.records
    resumed._log_result(FakeTrial(spec), {"history": [{"step": 15, "train/loss": 9.0}]}, 4000)
    assert "train/loss = 9.0 at step 15 again, 0.125 the first time" in caplog.text
    client, _, kids = sweep_runs(uri, "replay")
    history = {key: [(m.step, m.value) for m in client.get_metric_history(kids[0].info.run_id,
                                                                          key)]
               for key in ("train/loss", "eval/score")}
    assert history == {"train/loss": [(5, 0.5), (10, 0.25), (15, 0.125)],
                       "eval/score": [(10, 1.0)]}


# -- real sweeps on local Ray -----------------------------------------------------------------
def pendulum_jobs():
    """Three evaluation jobs, each with its own env factory (episode lengths 40, 41, 42)."""
    import functools

    import gymnasium as gym
    import torch

    from preforl.evaluate import EvalJob, PolicySnapshot
    from preforl.policy import MLPPolicy

    torch.manual_seed(0)
    policy = PolicySnapshot.of(MLPPolicy(3, 1, (16,), kind="fixed_var",
                                         action_low=-2 * torch.ones(1),
                                         action_high=2 * torch.ones(1)))
    return [EvalJob(functools.partial(gym.make, "Pendulum-v1", max_episode_steps=steps), policy,
                    seeds, num_envs=2) for steps, seeds in ((40, (1, 2)), (41, (3, 4)), (42, (5,)))]


def test_ray_executor_plays_the_first_job_here_and_the_others_as_tasks(local_ray):
    import pickle

    from preforl import env_pool
    from preforl.evaluate import LocalExecutor, run_episodes
    from sweeps.executor import RayExecutor

    jobs = pendulum_jobs()
    env_pool.close_idle_envs()
    results = RayExecutor().map(run_episodes, jobs)
    # only the first job's envs were built (and kept) in this process
    assert env_pool.idle_env_keys() == [pickle.dumps(jobs[0].make_env)]
    env_pool.close_idle_envs()
    assert [[r.length for r in records] for records in results] == [[40, 40], [41, 41], [42]]
    assert results == LocalExecutor().map(run_episodes, jobs)  # the same episodes, bit for bit
    env_pool.close_idle_envs()


def test_ray_executor_runs_its_local_job_on_its_device_and_cancels_the_tasks_if_it_fails(
        local_ray, monkeypatch):
    import ray

    from sweeps import executor

    devices, cancelled = [], []

    def failing(job):
        devices.append(job.device)
        raise RuntimeError("the local job failed")

    monkeypatch.setattr(executor, "run_episodes", failing)
    monkeypatch.setattr(ray, "cancel", cancelled.append)
    with pytest.raises(RuntimeError, match="the local job failed"):
        executor.RayExecutor(local_device="cuda:0").map(failing, pendulum_jobs())
    assert devices == ["cuda:0"] and len(cancelled) == 2


def observed_trials(task, algo, threads):
    """What the finished trials of a kind added to the calibration cache (sweeps/estimate.py):
    trials, steps and evaluation episodes, summed over the cache's entries of that kind."""
    path = Path(os.environ["PREFORL_CACHE"]) / "calibration.json"
    cache = json.loads(path.read_text()) if path.exists() else {}
    totals = {"trials": 0, "steps": 0, "episodes": 0}
    for key, entry in cache.items():
        suite, task_, sizes, threads_ = json.loads(key)[:4]
        if (task_, sizes["algo"], sizes["hidden"], threads_) == (task, algo, [16, 16], threads):
            for name in totals:
                totals[name] += entry.get("observed", {}).get(name, 0)
    return totals


def test_small_ablation_sweep_logs_every_trial(local_ray, tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    before = observed_trials("button-press", "preforl", 2)
    assert main([*LOCAL, "--algos", "preforl", "--grid", "sigma=0.01,0.05", "--seeds", "2",
                 "--storage", str(tmp_path / "ray"), "--tracking-uri", uri,
                 "--experiment", "abl"]) == 0
    # each trial added its own seconds for --dry-run: 20 steps, 2 evaluations of 2 episodes
    after = observed_trials("button-press", "preforl", 2)
    assert {name: after[name] - before[name] for name in after} == {
        "trials": 4, "steps": 80, "episodes": 16}
    captured = capsys.readouterr()
    out = captured.out
    assert "| button-press | preforl | sigma=0.01 |" in out and "2/2 |" in out
    # Tune's trial table: what tells the trials apart, the step, the score and the pair weight
    header = [line for line in out.splitlines() if "Trial name" in line][-1]  # with results
    for column in ("task", "algo", "sigma", "seed", "step", "score", "pair weight"):
        assert column in header, header
    assert "spec" not in header and "TensorBoard" not in captured.out + captured.err
    assert not list((tmp_path / "ray" / "abl").glob("*/events.out.tfevents*"))
    client, _, kids = sweep_runs(uri, "abl")
    report = tmp_path / "reports" / "abl"  # built at the end of the sweep, logged to its parent
    table = (report / "report.md").read_text()
    assert "| Task | PREFORL [sigma=0.01] (ours) | PREFORL [sigma=0.05] (ours) |" in table
    assert "| button-press | " in table and "(2) |" in table
    parent = kids[0].data.tags["mlflow.parentRunId"]
    assert "report/report.html" in {a.path for a in client.list_artifacts(parent, "report")}
    assert sorted(r.info.run_name for r in kids) == [
        f"metaworld-button-press-preforl-sigma={s}-seed{n}" for s in ("0.01", "0.05")
        for n in (0, 1)]
    for run in kids:
        assert run.info.status == "FINISHED"
        assert run.data.tags["suite"] == "metaworld" and run.data.tags["algo"] == "preforl"
        assert run.data.params["sigma"] in ("0.01", "0.05") and run.data.params["k"] == "20"
        assert run.data.params["dataset_id"].startswith("metaworld/button-press/")
        assert not any(p.startswith("config/") for p in run.data.params)
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "eval/score")]
        assert steps == [10, 20]
        assert [m.step for m in client.get_metric_history(run.info.run_id, "train/loss")] == \
            [5, 10, 15, 20]
        assert run.inputs.dataset_inputs[0].dataset.digest
        artifacts = [a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")]
        assert artifacts == ["checkpoint/checkpoint.pt"]


def test_resume_of_a_sweep_killed_before_tune_saved_its_state(local_ray, tmp_path):
    """A driver killed between Tune creating the sweep's folder (``tuner.pkl``) and its first
    state save: Tune cannot restore that (its restored trials had no config: KeyError 'spec'),
    so --resume starts the sweep anew there."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    state = tmp_path / "ray" / "early"
    state.mkdir(parents=True)
    (state / "tuner.pkl").write_bytes(b"what the killed driver left")
    (state / ".validate_storage_marker").write_text("")
    assert main([*LOCAL, "--algos", "bc", "--seeds", "1", "--storage", str(tmp_path / "ray"),
                 "--tracking-uri", uri, "--experiment", "early", "--resume"]) == 0
    _, _, kids = sweep_runs(uri, "early")
    assert [(r.info.run_name, r.info.status) for r in kids] == [
        ("metaworld-button-press-bc-seed0", "FINISHED")]


def test_a_resumed_sweep_logs_what_its_run_lacks_from_rays_storage(local_ray, tmp_path):
    """A driver killed during a tracking outage loses the writes it had queued, and Tune does
    not report again what it had recorded; the resumed sweep logs them from the trials'
    result.json. Here the whole record is lost (a new store): --resume of the finished sweep
    runs nothing and rebuilds it, points, params, checkpoint and end."""
    argv = [*LOCAL, "--algos", "bc", "--seeds", "1", "--storage", str(tmp_path / "ray"),
            "--experiment", "lost"]
    first, again = (f"sqlite:///{tmp_path}/{name}.db" for name in ("first", "again"))
    assert main([*argv, "--tracking-uri", first]) == 0
    assert main([*argv, "--tracking-uri", again, "--resume"]) == 0
    records = []
    for uri in (first, again):
        client, _, kids = sweep_runs(uri, "lost")
        (run,) = kids
        records.append((run.info.status, run.data.params, {
            key: [(m.step, m.value) for m in client.get_metric_history(run.info.run_id, key)]
            for key in run.data.metrics},
            [a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")]))
    assert records[0] == records[1] and records[1][0] == "FINISHED"
    assert records[1][2]["eval/score"] and records[1][3] == ["checkpoint/checkpoint.pt"]


def crash_once_trainable(trial):
    """train_trial, but the first attempt dies right after its first report."""
    from ray import tune

    from sweeps.trainable import train_trial

    marker = Path(tune.get_context().get_trial_dir()).parent / "crashed"
    report = tune.report

    def report_then_crash(metrics, checkpoint=None):
        report(metrics, checkpoint=checkpoint)
        if not marker.exists():
            marker.write_text(str(metrics["step"]))
            raise RuntimeError("injected crash")

    tune.report = report_then_crash
    try:
        train_trial(trial)
    finally:
        tune.report = report


def test_crashed_trial_is_retried_from_its_checkpoint(local_ray, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    storage = tmp_path / "ray"
    assert main([*LOCAL, "--algos", "bc", "--seeds", "1", "--storage", str(storage),
                 "--tracking-uri", uri, "--experiment", "crash"],
                trainable=crash_once_trainable) == 0
    assert (storage / "crash" / "crashed").read_text() == "10"
    results = [json.loads(line) for line in
               (storage / "crash" / "metaworld-button-press-bc-seed0" / "result.json")
               .read_text().splitlines()]
    # the retry's first report (iterations_since_restore 1) is step 20: it went on from step 10
    # (Ray may not keep the crashed attempt's row in result.json, so only the last is checked)
    assert [r["step"] for r in results] in ([10, 20], [20])
    assert (results[-1]["step"], results[-1]["iterations_since_restore"]) == (20, 1)
    _, _, kids = sweep_runs(uri, "crash")
    assert len(kids) == 1 and kids[0].info.status == "FINISHED"


def always_failing_seed1_trainable(trial):
    from sweeps.trainable import train_trial

    if trial["spec"]["seed"] == 1:
        raise ValueError("seed 1 is broken on purpose")
    train_trial(trial)


def test_failing_trial_is_reported_and_the_others_finish(local_ray, tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert main([*LOCAL, "--algos", "bc", "--seeds", "2", "--max-failures", "1",
                 "--storage", str(tmp_path / "ray"), "--tracking-uri", uri,
                 "--experiment", "fail"], trainable=always_failing_seed1_trainable) == 1
    captured = capsys.readouterr()
    assert "FAILED metaworld-button-press-bc-seed1" in captured.err
    assert "seed 1 is broken on purpose" in captured.err
    assert "| button-press | bc | - |" in captured.out and "1/2 |" in captured.out
    _, _, kids = sweep_runs(uri, "fail")
    status = {r.info.run_name: r.info.status for r in kids}
    assert status == {"metaworld-button-press-bc-seed0": "FINISHED",
                      "metaworld-button-press-bc-seed1": "FAILED"}
    failed = next(r for r in kids if r.info.status == "FAILED")
    assert "seed 1 is broken on purpose" in failed.data.tags["error"]


@pytest.mark.parametrize("stop", [  # Ctrl-C's path is the longer one: slow (pytest -m slow)
    signal.SIGKILL, pytest.param(signal.SIGINT, marks=pytest.mark.slow)], ids=["SIGKILL", "SIGINT"])
def test_killed_sweep_resumes_with_one_run_per_trial(tmp_path, stop):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "datasets"),
           "PYTHONPATH": str(ROOT)}
    argv = [sys.executable, "sweeps/run.py", *LOCAL, "--set", "steps=60", "--algos",
            "preforl,bc", "--seeds", "2", "--storage", str(tmp_path / "ray"),
            "--tracking-uri", uri, "--experiment", "kill"]
    code = start_and_stop(argv, env, tmp_path / "ray" / "kill", "*/checkpoint_000001", stop, 300)
    assert code == (INTERRUPTED if stop == signal.SIGINT else -signal.SIGKILL)
    resumed = subprocess.run([*argv, "--resume"], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    _, _, kids = sweep_runs(uri, "kill")
    assert sorted(r.info.run_name for r in kids) == sorted(
        f"metaworld-button-press-{a}-seed{s}" for a in ("preforl", "bc") for s in (0, 1))
    assert all(r.info.status == "FINISHED" for r in kids)


def test_several_pairs_follow_one_set_or_grid():
    from sweeps.run import parser

    args = parser().parse_args(["--suite", "metaworld", "--set", "steps=5", "k=20", "--set",
                                "lam=1", "--grid", "sigma=0.01,0.02", "alpha=0.1,1"])
    assert args.set == ["steps=5", "k=20", "lam=1"]
    assert args.grid == ["sigma=0.01,0.02", "alpha=0.1,1"]
