"""Searches (sweeps/search/: plan.py, searchers.py, tuner.py, grouped.py):
spaces validated before Ray starts, configurations named from their values, searchers that
resume where they stopped, and the trainable that trains a configuration's seeds in turn. The
searches on local 2-core Ray are in tests/test_search_runs.py."""

from pathlib import Path

import pytest
import torch

from preforl.suites import get_suite
from sweeps.cli import parser
from sweeps.plan import plan_sweep
from sweeps.run import main
from sweeps.search.plan import GroupSpec
from sweeps.search.space import parse_space

ROOT = Path(__file__).resolve().parents[1]
BASE = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick",
        "--set", "steps=20", "eval_every=10", "batch_size=8", "log_every=5", "--eval-episodes", "2"]
TINY = [*BASE, "--set", "hidden=16,16", "k=20", "window=40"]
SEARCH = [*TINY, "--search", "random", "--space", "sigma=loguniform:0.005:0.5",
          "lam=uniform:0.25:1"]


def plan(argv):
    return plan_sweep(parser().parse_args(argv))


# -- spaces: every bad one is refused with one line, before Ray starts -------------------------
@pytest.mark.parametrize("argv, fragment", [
    (["--space", "sigma=uniform:0.01"], "--space sigma=uniform:0.01: expected NAME=uniform:LO:HI"),
    (["--space", "sigma=normal:0:1"], "unknown distribution 'normal'; valid: uniform, loguniform"),
    (["--space", "sigmaa=uniform:0:1"], "unknown hyperparameter sigmaa; valid names:"),
    (["--space", "lam=uniform:0.5:2"], "--space lam=uniform:0.5:2: lam must be in (0, 1], got 2.0"),
    (["--space", "sigma=uniform:0.05:0.01"], "needs LO < HI"),
    (["--space", "sigma=loguniform:0:0.1"], "loguniform needs 0 < LO"),
    (["--space", "sigma=uniform:a:0.1"], "uniform bounds must be numbers, got 'a'"),
    (["--space", "k=uniform:10:50"], "k is a whole number; use k=int:LO:HI or choice"),
    (["--space", "k=int:10.5:20"], "int bounds must be whole numbers"),
    (["--space", "k=int:150:300"], "window must be >= k"),
    (["--space", "ratio=uniform:1:10"], "ratio must be a positive integer or inf, got 5.5"),
    (["--space", "policy=uniform:0:1"], "policy is a str, not a number; search it with "
                                        "policy=choice:A,B"),
    (["--space", "operators=choice:action,bogus"], "operators must be one of"),
    (["--space", "sigma=choice:0.01"], "choice needs two or more values"),
    (["--space", "sigma=choice:0.01,0.010"], "a value is listed twice"),
    (["--space", "k=choice:20,x"], "k='x' is not a valid int"),
    (["--space", "seed=int:0:3"], "seed is set by --seeds, not searched"),
    (["--space", "steps=int:10:20"], "steps is a trial's budget or schedule"),
    (["--space", "sigma=uniform:0.01:0.1", "sigma=uniform:0.01:0.2"], "sigma is given twice"),
    (["--space", "alpha=uniform:0.01:0.1", "--set", "alpha=0.1"],
     "alpha is both searched (--space) and fixed with --set"),
    ([], "--search random needs the space to search"),
    (["--space", "sigma=uniform:0.01:0.1", "--algos", "preforl,bc"],
     "searches one algorithm's hyperparameters"),
    (["--space", "sigma=uniform:0.01:0.1", "--grid", "lam=0.5,1"], "--grid is for grid sweeps"),
    (["--space", "sigma=uniform:0.01:0.1", "--ablation", "lambda"], "--ablation lambda is a grid"),
    (["--space", "sigma=uniform:0.01:0.1", "--scheduler", "asha", "--set", "eval_every=0"],
     "--scheduler asha stops configurations at evaluation points"),
    (["--space", "sigma=uniform:0.01:0.1", "--scheduler", "asha", "--grace-period", "50"],
     "--grace-period 50 is beyond the configurations' 20 steps"),
    (["--space", "sigma=uniform:0.01:0.1", "--grace-period", "10"], "pass --scheduler asha"),
])
def test_each_bad_search_gets_one_line_before_ray_starts(argv, fragment, capsys, tmp_path):
    assert main([*BASE, "--search", "random", *argv, "--storage", str(tmp_path / "ray")]) == 2
    err = capsys.readouterr().err
    assert fragment in err
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert not (tmp_path / "ray").exists()


@pytest.mark.parametrize("argv, fragment", [
    (["--space", "sigma=uniform:0.01:0.1"], "--space take effect with --search random or optuna"),
    (["--num-samples", "4", "--scheduler", "asha"], "--num-samples, --scheduler take effect"),
])
def test_a_grid_sweep_refuses_the_search_options(argv, fragment, capsys, tmp_path):
    assert main([*TINY, *argv, "--storage", str(tmp_path / "ray")]) == 2
    assert fragment in capsys.readouterr().err


def test_space_values_are_typed_and_the_paper_setting_comes_first():
    space = parse_space(["hidden=choice:16,16;32,32", "k=int:10:30", "ratio=choice:1,inf"])
    assert space["hidden"].choices == ("16,16", "32,32") and space["k"].low == 10
    searched = plan([*BASE, "--set", "k=20", "window=40", "--search", "random", "--space",
                     "sigma=loguniform:0.005:0.5", "lam=uniform:0.25:1",
                     "hidden=choice:16,16;32,32", "--seeds", "3"])
    search = searched.search
    assert search.first_point is None  # the profile's hidden (256,256,256) is not a choice
    searched = plan([*BASE, "--set", "k=20", "window=40", "--search", "random", "--space",
                     "sigma=loguniform:0.005:0.5", "lam=uniform:0.25:1",
                     "hidden=choice:16,16;256,256,256", "--seeds", "3"])
    search = searched.search
    assert search.first_point == {"sigma": 0.01, "lam": 0.5, "hidden": "256,256,256"}
    assert searched.experiment == "metaworld-random-quick"
    assert [t.key for t in searched.trials[:3]] == [
        f"metaworld-button-press-preforl-sigma=0.01-lam=0.5-hidden=256x256x256-"
        f"{search.group.digest(search.first_point)}-seed{s}" for s in range(3)]
    assert len(searched.trials) == 10 * 3  # --num-samples 10 (default) x 3 seeds, planned
    assert searched.trials[3].key == "metaworld-button-press-preforl-search1-seed0"
    outside = plan([*TINY, "--search", "random", "--space", "sigma=uniform:0.1:0.5"]).search
    assert outside.first_point is None and "sigma=0.01" in outside.note


def test_configuration_names_come_from_the_values_and_never_collide():
    group = GroupSpec("metaworld", ("door-open", "hammer"), "preforl", "quick", 2,
                      ("sigma", "hidden"), {"steps": 20})
    a, b = {"sigma": 0.012341, "hidden": "16,16"}, {"sigma": 0.012342, "hidden": "16,16"}
    assert group.key(a).startswith("metaworld-preforl-sigma=0.0123-hidden=16x16-")
    assert group.key(a) != group.key(b)  # rounded alike, told apart by the digest
    assert group.key(a) == group.key(dict(a))
    members = group.members(a)
    assert [(m.task, m.seed) for m in members] == [("door-open", 0), ("door-open", 1),
                                                   ("hammer", 0), ("hammer", 1)]
    assert members[3].key == group.key(a).replace("metaworld-", "metaworld-hammer-", 1) + "-seed1"
    assert members[0].values == {"steps": 20, "sigma": 0.012341, "hidden": (16, 16),
                                 "algo": "preforl", "seed": 0}
    assert members[0].ablation == "search" and members[0].swept == {"sigma": 0.012341,
                                                                     "hidden": (16, 16)}


CAMPAIGN = """
[[sweep]]
name = "searched"
suite = "metaworld"
tasks = ["button-press"]
profile = "quick"
seeds = 2
eval_episodes = 2
set = { steps = 20, eval_every = 10, hidden = [16, 16], batch_size = 8, k = 20, window = 40 }
search = "optuna"
space = { sigma = "loguniform:0.005:0.5", lam = "uniform:0.25:1" }
num_samples = 3
scheduler = "asha"
grace_period = 10
reduction_factor = 3
"""


def test_a_campaign_sweep_takes_the_search_keys_and_its_dry_run_counts_the_runs(
        tmp_path, capsys, monkeypatch):
    import ray

    from sweeps.campaign import load_campaign

    path = tmp_path / "tiny.toml"
    path.write_text(CAMPAIGN)
    sweep = load_campaign(str(path)).sweeps[0]
    assert sweep.argv[sweep.argv.index("--search") + 1] == "optuna"
    assert "sigma=loguniform:0.005:0.5" in sweep.argv and "--reduction-factor" in sweep.argv
    monkeypatch.setenv("PREFORL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    assert main(["--campaign", str(path), "--dry-run", "--storage", str(tmp_path / "ray")]) == 0
    out = capsys.readouterr().out
    assert "sweep tiny-searched: 6 trials" in out  # 3 configurations x 2 seeds
    assert "metaworld-button-press-preforl-search2-seed1" in out
    assert "tiny: 6 trials" in out and not ray.is_initialized()
    path.write_text(CAMPAIGN.replace('"loguniform:0.005:0.5"', '"loguniform:0:0.5"'))
    assert main(["--campaign", str(path), "--storage", str(tmp_path / "ray")]) == 2
    err = capsys.readouterr().err
    assert "sweep 'searched'" in err and "loguniform needs 0 < LO" in err
    path.write_text(CAMPAIGN.replace("num_samples = 3", "num_samples = \"3\""))
    assert main(["--campaign", str(path), "--storage", str(tmp_path / "ray")]) == 2
    assert "key num_samples must be a whole number" in capsys.readouterr().err


def test_asha_rungs_are_saved_and_restored_by_the_scheduler_state_callback():
    from types import SimpleNamespace

    from ray.tune.schedulers import ASHAScheduler, TrialScheduler

    from sweeps.search.searchers import SchedulerState

    def asha():
        return ASHAScheduler(time_attr="step", metric="objective", mode="max", max_t=40,
                             grace_period=10, reduction_factor=2)

    before = asha()
    bracket = before._brackets[0]
    for name, score in (("a", 90.0), ("b", 10.0)):
        trial = SimpleNamespace(trial_id=name)
        before._trial_info[name] = bracket
        bracket.on_result(trial, 10, score)
    state = SchedulerState(before).get_state()
    after = asha()
    SchedulerState(after).set_state(state)
    rung = after._brackets[0]._rungs[-1]  # the first rung (rungs are kept in reverse)
    assert rung[0] == 10 and rung[1] == {"a": 90.0, "b": 10.0}
    # a newcomer below the restored rung's median is stopped; against empty rungs it would go on
    newcomer = SimpleNamespace(trial_id="c")
    assert after._brackets[0].on_result(newcomer, 10, 20.0) == TrialScheduler.STOP
    assert asha()._brackets[0].on_result(newcomer, 10, 20.0) == TrialScheduler.CONTINUE


def test_the_search_table_shows_searched_floats_to_four_digits_and_the_rest_as_logged():
    from tracking.search_report import ConfigScore, SearchSection

    best = ConfigScore("metaworld-preforl-sigma=0.0022-k=20-policy=gaussian-637bf062",
                       {"sigma": "0.002195163083876032", "k": "20", "policy": "gaussian"},
                       (57.5, 55.0, 60.0), 2)
    section = SearchSection("s", "optuna", "sigma=loguniform:0.002:0.2", "mean", "asha",
                            ["sigma", "k", "policy"], [best], [], 0)
    markdown = section.markdown()
    row = next(line for line in markdown if line.startswith("| 1 |"))
    assert row == ("| 1 | metaworld-preforl-sigma=0.0022-k=20-policy=gaussian-637bf062 | 0.002195 "
                   "| 20 | gaussian | 57.5 [55.0, 60.0] | 2 |")
    assert "| mean [95% CI] |" in "\n".join(markdown)  # seeds not recorded: no caveat
    section.seeds = 2  # two seeds: the "interval" is their range, and the section says so
    markdown = "\n".join(section.markdown())
    assert "| mean [seeds' range] |" in markdown
    assert "With 2 seeds per task the bootstrap interval is only the range" in markdown


def test_the_objective_pools_tasks_and_seeds_on_each_suites_scale():
    from tracking.objective import group_score, group_score_ci, normalised

    assert normalised("metaworld", "door-open", 40.0) == 40.0  # success % already
    assert normalised("maze2d", "umaze", 2.22) == pytest.approx(100.0)  # the paper's goals
    assert normalised("maze2d", "large", 0.315) == pytest.approx(50.0)
    scores = {"umaze": [2.22, 1.11], "large": [0.63, 0.0]}  # 100, 50, 100, 0
    assert group_score("maze2d", scores) == pytest.approx(62.5)
    assert group_score("maze2d", scores, "iqm") == pytest.approx(75.0)  # middle two: 50, 100
    point, low, high = group_score_ci("metaworld", {"a": [0.0, 100.0], "b": [50.0, 50.0]})
    assert point == pytest.approx(50.0) and low < point < high
    with pytest.raises(ValueError, match="unknown statistic"):
        group_score("metaworld", {"a": [1.0]}, "median")


# -- searchers: deterministic, distinct, restorable -------------------------------------------
def tune_space(search_plan):
    from sweeps.search.searchers import domain

    return {"group": search_plan.group.as_dict(), "cpus": 1, "eval_workers": 1,
            **{n: domain(d) for n, d in search_plan.space.items()}}


def suggest_keys(searcher, search_plan, n, start=0):
    group = search_plan.group
    keys = []
    for i in range(start, start + n):
        config = searcher.suggest(f"t{i}")
        keys.append(group.key(group.params(config)))
    return keys


@pytest.mark.parametrize("kind", ["random", "optuna"])
def test_a_restored_searcher_suggests_what_a_straight_one_would(kind, tmp_path):
    from sweeps.search.searchers import searcher

    search_plan = plan([*SEARCH, "--search", kind, "--search-seed", "3"]).search
    space = tune_space(search_plan)

    def fresh():
        s = searcher(search_plan)
        s.set_search_properties("objective", "max", space)
        return s

    straight = suggest_keys(fresh(), search_plan, 5)
    assert len(set(straight)) == 5
    assert straight[0] == search_plan.group.key(search_plan.first_point)  # the paper's first
    interrupted = fresh()
    assert suggest_keys(interrupted, search_plan, 2) == straight[:2]
    # saved as Tune saves it: the wrappers' get_state, the base searcher's save_to_dir
    state = interrupted.get_state()
    interrupted.searcher.save_to_dir(str(tmp_path), "s")
    restored = fresh()
    restored.set_state(state)
    restored.searcher.restore_from_dir(str(tmp_path))
    assert suggest_keys(restored, search_plan, 3, start=2) == straight[2:]
    if kind == "random":  # independent draws: what trials score changes nothing
        told = fresh()
        suggest_keys(told, search_plan, 2)
        told.on_trial_complete("t0", result={"objective": 50.0})
        told.on_trial_complete("t1", error=True)
        assert suggest_keys(told, search_plan, 3, start=2) == straight[2:]


def test_no_configuration_is_suggested_twice_and_invalid_ones_are_skipped():
    from ray.tune.search import Searcher

    from sweeps.search.searchers import searcher

    search_plan = plan([*BASE, "--search", "random", "--space", "sigma=choice:0.01,0.05",
                        "k=choice:20,50", "window=choice:40,60", "--num-samples", "20"]).search
    s = searcher(search_plan)
    s.set_search_properties("objective", "max", tune_space(search_plan))
    configs = []
    for i in range(10):
        config = s.suggest(f"t{i}")
        if config == Searcher.FINISHED:
            break
        configs.append((config["sigma"], config["k"], config["window"]))
    # every distinct valid setting once; k=50 with window=40 is not a valid config
    assert sorted(configs) == sorted((s, k, w) for s in ("0.01", "0.05") for k, w in (
        ("20", "40"), ("20", "60"), ("50", "60")))
    assert {why for _, why in s.rejected} >= {"suggested before",
                                               "window must be >= k (k=50), got 40"}


# -- the trainable: seeds in turn, each as it would train alone --------------------------------
def test_a_configuration_trains_each_seed_exactly_as_alone_and_resumes(monkeypatch, tmp_path):
    from preforl.trainer import Trainer
    from sweeps.search import grouped
    from tests.conftest import make_toy_dataset

    dataset = make_toy_dataset()
    monkeypatch.setattr(grouped, "load_dataset", lambda *args, **kwargs: dataset)
    group = GroupSpec("metaworld", ("button-press",), "preforl", "quick", 3, ("sigma",),
                      {"steps": 20, "eval_every": 10, "hidden": (16, 16), "batch_size": 8,
                       "k": 20, "window": 40, "log_every": 5, "eval_episodes": 0})
    specs = group.members({"sigma": 0.05})
    run = grouped.GroupRun(specs)
    run.advance()
    assert run.step == 10
    run.save(tmp_path)
    run.advance()
    assert run.done
    config = specs[1].config(get_suite("metaworld"))
    alone = Trainer.create(config, dataset)
    alone.fit(until=10)
    alone.fit(until=20)
    for name, value in alone.policy.state_dict().items():
        assert torch.equal(value, run.members[1].trainer.policy.state_dict()[name]), name
    assert not torch.equal(run.members[0].trainer.policy.state_dict()["net.0.weight"],
                           run.members[1].trainer.policy.state_dict()["net.0.weight"])
    resumed = grouped.GroupRun(specs)
    resumed.load(tmp_path)
    assert resumed.step == 10
    resumed.advance()
    for member, again in zip(run.members, resumed.members, strict=True):
        for name, value in member.trainer.policy.state_dict().items():
            assert torch.equal(value, again.trainer.policy.state_dict()[name]), name
