"""``dataset_seed``: the base seed of a generated suite's demonstration set, fixed (0, the
default) or each training seed's own (``seed``), from ``--set`` to the dataset a run and a
sweep's trials read and the params they log."""

import dataclasses
import functools
import re

import pytest

from preforl.__main__ import main
from preforl.config import TrainConfig, parse_assignments
from preforl.data import maze2d
from preforl.data import metaworld as mw
from preforl.errors import ConfigError, DatasetError
from preforl.run import load_dataset, train_run
from preforl.suites import get_suite
from sweeps.cli import parser
from sweeps.plan import plan_sweep
from sweeps.preflight import generated_datasets
from tests.conftest import make_toy_dataset

TASK = "door-open"
EPISODES = 2  # tiny datasets: the suite's own have 50 demonstrations (about 9 s each)
SMALL = {"k": 20, "window": 40, "hidden": (16,), "batch_size": 4, "steps": 2, "log_every": 1,
         "eval_episodes": 0, "checkpoint_every": 0}


def tiny_metaworld():
    """The metaworld suite on ``EPISODES``-demonstration datasets."""
    return dataclasses.replace(
        get_suite("metaworld"), load_dataset=lambda task, seed: mw.load(task, EPISODES, seed),
        collect=functools.partial(mw.collect, episodes=EPISODES, progress=False),
        dataset_id=lambda task, seed: mw.dataset_id(task, EPISODES, seed))


class ParamsLogger:
    """Keeps the params a run logs; drops the rest."""

    def __init__(self):
        self.params = {}

    def log_params(self, params):
        self.params.update(params)

    def log_metrics(self, metrics, step):
        pass

    def log_artifact(self, path):
        pass

    def close(self):
        pass


# --- parsing and validation -------------------------------------------------------------------

def test_set_takes_the_word_seed_or_a_base_seed_and_resolves_it():
    suite = get_suite("metaworld")
    assert suite.config("quick", seed=2).dataset_seed == 0  # the default: one dataset for all
    by_seed = suite.config("quick", seed=2, **parse_assignments(["dataset_seed=seed"]))
    assert by_seed.dataset_seed == "seed" and by_seed.data_seed == 2
    fixed = suite.config("quick", seed=2, **parse_assignments(["dataset_seed=3"]))
    assert fixed.dataset_seed == 3 and fixed.data_seed == 3
    # the params keep the mode, so the runs of one sweep share the value
    assert by_seed.to_params()["dataset_seed"] == "seed" and fixed.to_params()["dataset_seed"] == 3
    assert TrainConfig.from_values(by_seed.to_params()) == by_seed


@pytest.mark.parametrize("value", ["-1", "1.5", "Seed", "seeds", "", True])
def test_bad_values_name_the_field_the_value_and_what_is_allowed(value):
    with pytest.raises(ConfigError, match=re.escape(
            f"dataset_seed must be an integer >= 0 or the word 'seed' (the training seed's own "
            f"dataset), got {-1 if value == '-1' else value!r}")):
        TrainConfig.from_values({"dataset_seed": value})


def test_train_help_documents_it(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert re.search(r"dataset_seed\s+generated suites \(metaworld, maze2d\): the base seed of "
                     r"the\s+demonstration set", capsys.readouterr().out)


def test_a_published_suite_refuses_it_before_training(capsys, tmp_path):
    argv = ["train", "--suite", "antmaze", "--task", "umaze-diverse", "--out",
            str(tmp_path / "run"), "--set", "dataset_seed=seed"]
    assert main(argv) == 2
    assert ("dataset_seed=seed is for generated suites only (metaworld, metaworld-full-demos, "
            "maze2d); suite antmaze reads published datasets") in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    assert get_suite("antmaze").config("paper", dataset_seed="0").dataset_seed == 0
    with pytest.raises(ConfigError, match="suite antmaze reads published datasets"):
        train_run(get_suite("antmaze"), "umaze-diverse", TrainConfig(dataset_seed=1),
                  tmp_path / "run")
    sweep = parser().parse_args(["--suite", "sparse-mujoco", "--tasks", "hopper-medium",
                                 "--set", "dataset_seed=2"])
    with pytest.raises(ConfigError, match="suite sparse-mujoco reads published datasets"):
        plan_sweep(sweep)


@pytest.mark.parametrize("values", [{"dataset_seed": "100"}, {"dataset_seed": "seed", "seed": "100"}])
def test_a_base_seed_past_the_demonstration_range_is_refused(values):
    """Demonstration reset seeds stay below the evaluation seeds: base seeds 0-99."""
    assert get_suite("metaworld").config("quick", dataset_seed="99").data_seed == 99
    with pytest.raises(ConfigError, match="generated datasets take base seeds 0-99"):
        get_suite("metaworld").config("quick", **values)


# --- the dataset a run reads ------------------------------------------------------------------

@pytest.mark.parametrize(("suite", "obs", "expected"), [
    ("metaworld", "state", "metaworld/door-open/scripted-n50-s3-h25-v0"),
    ("metaworld", "image", "metaworld/door-open/scripted-n50-s3-h25-img84-v0"),
    ("metaworld-full-demos", "state", "metaworld/door-open/scripted-n50-s3-h500-v0"),
    ("maze2d", "state", "maze2d/umaze/planner-n1000-s3-a50-v0"),
])
def test_each_generated_suite_reads_the_dataset_of_the_base_seed(root, suite, obs, expected):
    variant = get_suite(suite).for_obs(obs)
    task = expected.split("/")[1]
    assert variant.dataset_id is not None and variant.dataset_id(task, 3) == expected
    loaders = [variant.load_dataset] + ([variant.failures_dataset] if variant.failures_dataset
                                        else [])
    for load in loaders:  # nothing on disk: the error names the dataset looked for
        with pytest.raises(DatasetError, match=re.escape(f"Minari dataset {expected!r}")):
            load(task, 3)


def test_seeds_read_their_own_datasets_with_seed_and_one_with_a_fixed_base_seed(root):
    suite = tiny_metaworld()

    def dataset(seed, dataset_seed):
        config = TrainConfig(seed=seed, dataset_seed=dataset_seed, **SMALL)
        return load_dataset(suite, TASK, algo=config.algo, seed=config.data_seed)

    first, second = dataset(0, "seed"), dataset(1, "seed")
    assert first.dataset_id == mw.dataset_id(TASK, EPISODES, 0)
    assert second.dataset_id == mw.dataset_id(TASK, EPISODES, 1)
    # other demonstrations: other reset seeds, so other initial task configurations
    assert not first.observations[first.starts[0]].equal(second.observations[second.starts[0]])
    fixed = [dataset(seed, 0) for seed in (0, 1)]
    assert {d.dataset_id for d in fixed} == {first.dataset_id}
    assert fixed[1].observations.equal(first.observations)


def test_a_run_logs_the_mode_and_the_dataset_of_its_base_seed(root, tmp_path):
    logger = ParamsLogger()
    config = TrainConfig(seed=1, dataset_seed="seed", **SMALL)
    result = train_run(tiny_metaworld(), TASK, config, tmp_path / "run", logger=logger,
                       device="cpu")
    assert logger.params["dataset_seed"] == "seed"
    assert logger.params["dataset_id"] == result["dataset_id"] == mw.dataset_id(TASK, EPISODES, 1)
    assert "-s1-" in result["dataset_id"] and result["config"]["dataset_seed"] == "seed"


# --- sweeps -----------------------------------------------------------------------------------

def _plan(*options):
    return plan_sweep(parser().parse_args(["--suite", "metaworld", "--tasks",
                                           "door-open,button-press", "--seeds", "2",
                                           "--profile", "quick", *options]))


def test_a_sweep_lists_one_dataset_per_task_and_seed_with_seed():
    def ids(plan):
        return generated_datasets([(plan.suite, plan.trials)])

    assert ids(_plan()) == [mw.dataset_id("door-open"), mw.dataset_id("button-press")]
    assert ids(_plan("--set", "dataset_seed=3")) == [mw.dataset_id("door-open", seed=3),
                                                     mw.dataset_id("button-press", seed=3)]
    per_seed = _plan("--set", "dataset_seed=seed")
    assert len(per_seed.trials) == 8  # 2 tasks x 2 seeds x (preforl, bc): 2 trials a dataset
    assert ids(per_seed) == [mw.dataset_id(task, seed=seed) for task in ("door-open", "button-press")
                             for seed in (0, 1)]
    images = _plan("--set", "dataset_seed=seed", "obs=image")
    assert ids(images)[1] == mw.dataset_id("door-open", seed=1, obs="image")
    maze = plan_sweep(parser().parse_args(["--suite", "maze2d", "--tasks", "umaze", "--algos",
                                           "cpl", "--seeds", "2", "--set", "dataset_seed=seed"]))
    assert ids(maze) == [maze2d.dataset_id("umaze", seed=seed) for seed in (0, 1)]
    published = plan_sweep(parser().parse_args(["--suite", "sparse-mujoco", "--tasks",
                                                "hopper-medium", "--seeds", "2"]))
    assert ids(published) == []  # check_datasets's


def test_the_dry_run_lists_the_datasets_the_trials_will_make(root, capsys, monkeypatch):
    from sweeps import estimate
    from sweeps.run import main as sweep_main

    monkeypatch.setattr(estimate, "calibrate", lambda *args: estimate.Calibration(0.01, 1.0, 0.0))
    cached = root / mw.dataset_id(TASK, seed=0) / "data"  # seed 0's, as a cache holds it
    cached.mkdir(parents=True)
    (cached / "metadata.json").write_text("{}")
    argv = ["--suite", "metaworld", "--tasks", TASK, "--algos", "bc", "--seeds", "2",
            "--profile", "quick", "--set", "dataset_seed=seed", "--dry-run"]
    assert sweep_main(argv) == 0
    out = capsys.readouterr().out
    assert f"generated datasets: 2, 1 of them not in {root} yet" in out
    assert f"  {mw.dataset_id(TASK, seed=1)}\n" in out
    assert f"  {mw.dataset_id(TASK, seed=0)}\n" not in out


def test_a_search_trial_gives_each_seed_its_own_dataset(monkeypatch):
    from sweeps.search import grouped
    from sweeps.search.plan import GroupSpec

    loaded = []

    def load(suite, task, **options):
        loaded.append((task, options["seed"]))
        return make_toy_dataset()

    monkeypatch.setattr(grouped, "load_dataset", load)
    for dataset_seed, expected in (("seed", [0, 1, 2]), (0, [0])):
        loaded.clear()
        group = GroupSpec("metaworld", ("button-press",), "preforl", "quick", 3, ("sigma",),
                          {**SMALL, "dataset_seed": dataset_seed})
        run = grouped.GroupRun(group.members({"sigma": 0.05}), device="cpu")
        assert loaded == [("button-press", seed) for seed in expected]
        assert len({id(m.dataset) for m in run.members}) == len(expected)
