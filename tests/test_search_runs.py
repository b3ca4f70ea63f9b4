"""Searches on a local 2-core Ray (random, Optuna, ASHA, a SIGKILLed or Ctrl-C'd search
resumed): one MLflow run per configuration, task and seed, and the scheduler's stops said."""

import dataclasses
import signal
import subprocess
import sys

import pytest

from preforl.inference import resolve_precision
from sweeps.outcome import INTERRUPTED
from sweeps.run import main
from tests.conftest import ROOT, driver_env, start_and_stop, sweep_runs
from tests.test_search import SEARCH, TINY, plan, suggest_keys, tune_space


def by_config(kids):
    groups = {}
    for run in kids:
        groups.setdefault(run.data.tags["config"], []).append(run)
    return groups


def test_random_search_logs_one_run_per_configuration_and_seed(local_ray, tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert main([*SEARCH, "--num-samples", "4", "--seeds", "2", "--storage",
                 str(tmp_path / "ray"), "--tracking-uri", uri, "--experiment", "rnd"]) == 0
    out = capsys.readouterr().out
    client, parent, kids = sweep_runs(uri, "rnd")
    groups = by_config(kids)
    assert len(groups) == 4 and all(len(runs) == 2 for runs in groups.values())
    assert parent.data.params["search"] == "random" and parent.data.params["seeds"] == "2"
    search_plan = plan([*SEARCH, "--num-samples", "4", "--seeds", "2"]).search
    paper = search_plan.group.key(search_plan.first_point)
    assert paper in groups  # the paper's setting was evaluated
    assert f"| {paper} |" in out and "finished |" in out
    for key, runs in groups.items():
        assert sorted(r.info.run_name for r in runs) == [
            key.replace("metaworld-", "metaworld-button-press-", 1) + f"-seed{s}" for s in (0, 1)]
        for run in runs:
            assert run.info.status == "FINISHED" and "stopped_at_step" not in run.data.tags
            assert run.data.tags["ablation"] == "search" and run.data.tags["swept"] == "sigma,lam"
            assert run.data.params["k"] == "20" and run.data.params["dataset_id"]
            assert run.data.params["precision"] == "auto"  # the quick profile's, resolved here:
            assert run.data.tags["trained_precision"] == resolve_precision("auto", "cpu")
            steps = [m.step for m in client.get_metric_history(run.info.run_id, "eval/score")]
            assert steps == [10, 20]
            assert [a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")] == \
                ["checkpoint/checkpoint.pt"]
        assert len({r.data.params["sigma"] for r in runs}) == 1
        assert {r.data.tags["seed"] for r in runs} == {"0", "1"}
    report = (tmp_path / "reports" / "rnd" / "report.md").read_text()
    assert "## Search rnd: random over sigma=loguniform:0.005:0.5 lam=uniform:0.25:1" in report
    assert "4 configurations: 4 ran to the end, 0 stopped early" in report
    assert (tmp_path / "reports" / "rnd" / "search_rnd.png").exists()


def test_optuna_search_runs_and_logs_its_configurations(local_ray, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert main([*SEARCH, "--search", "optuna", "--num-samples", "3", "--seeds", "2",
                 "--max-concurrent", "2", "--storage", str(tmp_path / "ray"),
                 "--tracking-uri", uri, "--experiment", "tpe"]) == 0
    _, parent, kids = sweep_runs(uri, "tpe")
    groups = by_config(kids)
    assert parent.data.params["search"] == "optuna"
    assert len(groups) == 3 and all(len(runs) == 2 for runs in groups.values())
    assert all(r.info.status == "FINISHED" for r in kids)


def sigma_scored_trainable(trial):
    """train_group, but a configuration's evaluation score is 100 - 200 sigma (no episodes):
    a sigma of half the action range scores 0, the paper's 0.01 scores 98."""
    from sweeps.search import grouped

    def evaluator(suite, task, config, executor=None, jobs=1):
        return lambda policy: {"score": 100.0 - 200.0 * config.sigma}

    grouped.evaluator = evaluator
    grouped.train_group(trial)


def test_asha_stops_a_clearly_bad_configuration_and_says_so(local_ray, tmp_path, capsys):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    assert main([*TINY, "--search", "random", "--space", "sigma=choice:0.01,0.5",
                 "--num-samples", "2", "--max-concurrent", "1", "--seeds", "2",
                 "--scheduler", "asha", "--grace-period", "10", "--reduction-factor", "2",
                 "--storage", str(tmp_path / "ray"), "--tracking-uri", uri,
                 "--experiment", "asha"], trainable=sigma_scored_trainable) == 0
    out = capsys.readouterr().out
    client, _, kids = sweep_runs(uri, "asha")
    groups = by_config(kids)
    assert len(groups) == 2
    good, bad = (next(runs for runs in groups.values() if runs[0].data.params["sigma"] == s)
                 for s in ("0.01", "0.5"))
    for run in bad:
        assert run.info.status == "FINISHED"
        assert run.data.tags["stopped_by"] == "asha" and run.data.tags["stopped_at_step"] == "10"
        assert [m.step for m in client.get_metric_history(run.info.run_id, "eval/score")] == [10]
    for run in good:
        assert "stopped_at_step" not in run.data.tags
        assert [m.step for m in client.get_metric_history(run.info.run_id, "eval/score")] == \
            [10, 20]
    assert "stopped at step 10" in out
    report = (tmp_path / "reports" / "asha" / "report.md").read_text()
    assert "2 configurations: 1 ran to the end, 1 stopped early by the scheduler (asha)" in report
    assert "Stopped: 1 at step 10" in report
    assert "left out: 2 stopped early by the scheduler" in report
    assert report.count("sigma=0.5") == 0 or "| 1 |" in report  # the stopped one is not ranked
    ranked = [line for line in report.splitlines() if line.startswith("| 1 |")]
    assert len(ranked) == 1 and "sigma=0.01" in ranked[0]


@pytest.mark.parametrize("stop", [  # Ctrl-C's path is the longer one: slow (pytest -m slow)
    signal.SIGKILL, pytest.param(signal.SIGINT, marks=pytest.mark.slow)], ids=["SIGKILL", "SIGINT"])
def test_a_killed_search_resumes_with_its_searcher_and_one_run_per_member(tmp_path, stop):
    from sweeps.search.searchers import searcher

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    env = driver_env(tmp_path)
    options = [*SEARCH, "--set", "steps=40", "--num-samples", "3", "--seeds", "2",
               "--max-concurrent", "1", "--search-seed", "7"]
    argv = [sys.executable, "sweeps/run.py", *options, "--num-cpus", "2", "--storage",
            str(tmp_path / "ray"), "--tracking-uri", uri, "--experiment", "kill"]
    state = tmp_path / "ray" / "kill"
    code = start_and_stop(argv, env, state, "*/checkpoint_000001", stop)
    assert code == (INTERRUPTED if stop == signal.SIGINT else -signal.SIGKILL)
    resumed = subprocess.run([*argv, "--resume"], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "\n3 configurations in " in resumed.stdout  # Tune ran three trials, no more
    # what a straight run samples: the same searcher, asked three times
    search_plan = dataclasses.replace(plan(options).search, max_concurrent=None)
    straight = searcher(search_plan)
    straight.set_search_properties("objective", "max", tune_space(search_plan))
    expected = suggest_keys(straight, search_plan, 3)
    _, _, kids = sweep_runs(uri, "kill")
    groups = by_config(kids)
    assert sorted(groups) == sorted(expected)
    assert sorted(r.info.run_name for r in kids) == sorted(
        k.replace("metaworld-", "metaworld-button-press-", 1) + f"-seed{s}"
        for k in expected for s in (0, 1))
    assert all(r.info.status == "FINISHED" for r in kids)
    trial_dirs = [p.name for p in state.iterdir() if p.is_dir() and p.name.startswith("metaworld")]
    assert sorted(trial_dirs) == sorted(expected)  # no configuration was evaluated twice
