"""The sweep service on local 2-core Ray with a sqlite MLflow store in a temp dir."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from sweeps.outcome import INTERRUPTED
from sweeps.run import main
from tests.conftest import ROOT, driver_env, start_and_stop, sweep_runs

TINY = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick",
        "--set", "steps=20", "--set", "eval_every=10", "--set", "hidden=16,16",
        "--set", "batch_size=8", "--set", "k=20", "--set", "window=40", "--set", "log_every=5",
        "--eval-episodes", "2"]
LOCAL = [*TINY, "--num-cpus", "2", "--eval-workers", "1"]  # a trial and its evaluation task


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
    """A --verbose sweep (Tune's own table on the terminal, no driver.log; the default's
    terminal: tests/test_sweep_terminal.py)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    before = observed_trials("button-press", "preforl", 2)
    assert main([*LOCAL, "--algos", "preforl", "--grid", "sigma=0.01,0.05", "--seeds", "2",
                 "--storage", str(tmp_path / "ray"), "--tracking-uri", uri,
                 "--experiment", "abl", "--verbose"]) == 0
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
    assert "Result for " in out and not (tmp_path / "ray" / "abl" / "driver.log").exists()
    assert not list((tmp_path / "ray" / "abl").glob("*/events.out.tfevents*"))
    client, _, kids = sweep_runs(uri, "abl")
    report = tmp_path / "reports" / "abl"  # built at the end of the sweep, logged to its parent
    table = (report / "report.md").read_text()
    # the sizes --set fixed, not the quick profile's, are part of what each column is
    fixed = "batch_size=8, hidden=16,16, k=20, steps=20, window=40"
    assert (f"| Task | PREFORL [sigma=0.01, {fixed}] (ours) | PREFORL [sigma=0.05, {fixed}] "
            f"(ours) |") in table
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
        # the quick profile's precision=auto, and what it became on this machine
        from preforl.inference import resolve_precision

        assert run.data.params["precision"] == "auto"
        assert run.data.tags["trained_precision"] == resolve_precision("auto", "cpu")
        assert not any(p.startswith("config/") for p in run.data.params)
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "eval/score")]
        assert steps == [10, 20]
        assert [m.step for m in client.get_metric_history(run.info.run_id, "train/loss")] == \
            [5, 10, 15, 20]
        assert run.inputs.dataset_inputs[0].dataset.digest
        artifacts = [a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")]
        assert artifacts == ["checkpoint/checkpoint.pt"]


def test_a_trial_in_a_reused_process_logs_what_it_logs_in_a_fresh_one(local_ray, tmp_path):
    """Trials reuse their process (Tune's reuse_actors): BC run after PREFORL in one process
    (one 2-CPU trial at a time) logs the same points, params and final checkpoint, bit for bit,
    as BC alone in a process of its own."""
    from tests import chaos

    argv = [*TINY, "--num-cpus", "2", "--cpus-per-trial", "2", "--seeds", "1",
            "--experiment", chaos.EXPERIMENT]
    records, pids = {}, {}
    for name, algos in (("after", "preforl,bc"), ("alone", "bc")):
        uri = f"sqlite:///{tmp_path}/{name}.db"
        assert main([*argv, "--algos", algos, "--tracking-uri", uri,
                     "--storage", str(tmp_path / name)]) == 0
        records[name] = chaos.read_record(uri, tmp_path / f"{name}-artifacts")
        pids[name] = {json.loads(line)["pid"] for result in
                      (tmp_path / name / chaos.EXPERIMENT).glob("*/result.json")
                      for line in result.read_text().splitlines()}
    assert len(pids["after"]) == 1 and pids["after"] != pids["alone"]  # reused; then fresh
    key = "metaworld-button-press-bc-seed0"
    after, alone = records["after"], records["alone"]
    assert after.histories[key] == alone.histories[key] and after.histories[key]["eval/score"]
    assert after.params[key] == alone.params[key]
    assert chaos._same(after.checkpoints[key], alone.checkpoints[key])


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


# slow (pytest -m slow; 85-97 s beside a campaign): two driver starts. The default run tests the
# reordering itself (tests/test_sweeps_checks.py)
@pytest.mark.slow
def test_a_restored_sweep_starts_its_pending_trials_in_the_plans_order(tmp_path):
    """Tune saves a sweep's trials from a set, in any order, and a restored sweep starts its
    pending trials in the saved order; --resume puts them back in the plan's, seed by seed.
    Here the sweep is stopped (Ctrl-C) at its first checkpoint and its saved order reversed:
    without the reordering the resumed sweep would start seed 1's BC before seed 0's. One trial
    runs at a time (LOCAL: 2 CPUs)."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    folder = tmp_path / "ray" / "order"
    argv = [sys.executable, "sweeps/run.py", *LOCAL, "--algos", "preforl,bc", "--seeds", "2",
            "--storage", str(tmp_path / "ray"), "--tracking-uri", uri, "--experiment", "order"]
    env = driver_env(tmp_path)
    assert start_and_stop(argv, env, folder, "*/checkpoint_000000", signal.SIGINT,
                          300) == INTERRUPTED
    for path in folder.glob("experiment_state-*.json"):
        state = json.loads(path.read_text())
        state["trial_data"].reverse()
        path.write_text(json.dumps(state))
    resumed = subprocess.run([*argv, "--resume"], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    _, _, kids = sweep_runs(uri, "order")  # a trial's run starts when the trial does
    assert [r.info.run_name for r in sorted(kids, key=lambda r: r.info.start_time)] == [
        f"metaworld-button-press-{algo}-seed{seed}" for seed in (0, 1) for algo in ("preforl", "bc")]
    assert all(r.info.status == "FINISHED" for r in kids)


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
    # the live view says it too, as it happens (Tune's traceback is in driver.log)
    (line,) = [line for line in captured.out.splitlines() if " FAILED: " in line]
    assert " bc " in line and line.endswith("ValueError: seed 1 is broken on purpose")
    assert "Traceback" not in captured.out + captured.err
    assert "seed 1 is broken on purpose" in (tmp_path / "ray" / "fail" / "driver.log").read_text()
    assert "| button-press | bc | - |" in captured.out and "1/2 |" in captured.out
    _, _, kids = sweep_runs(uri, "fail")
    status = {r.info.run_name: r.info.status for r in kids}
    assert status == {"metaworld-button-press-bc-seed0": "FINISHED",
                      "metaworld-button-press-bc-seed1": "FAILED"}
    failed = next(r for r in kids if r.info.status == "FAILED")
    assert "seed 1 is broken on purpose" in failed.data.tags["error"]


# slow (pytest -m slow): the default run SIGKILLs a sweep's driver and resumes it in the chaos
# short form (tests/test_chaos.py) and in a campaign's second sweep (tests/test_campaign.py)
@pytest.mark.slow
@pytest.mark.parametrize("stop", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_killed_sweep_resumes_with_one_run_per_trial(tmp_path, stop):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    env = driver_env(tmp_path)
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
