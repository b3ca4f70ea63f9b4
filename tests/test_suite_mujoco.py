"""Sparse-MuJoCo suite: registry, 75th-percentile threshold and sparse labels, atomic cached
medium+expert combination, missing data, end to end on tiny Minari datasets made from real
Hopper-v5 rollouts in a temp MINARI_DATASETS_PATH."""

import json
import os
import shutil

import minari
import numpy as np
import pytest

from preforl import suites
from preforl.__main__ import main
from preforl.data import d4rl, mujoco
from preforl.data.minari_store import dataset_exists
from preforl.data.trajectories import DatasetError
from preforl.evaluate import EpisodeRecord
from tests.conftest import assert_matches_one_env_loop
from tests.minari_fixtures import rollout_dataset


def hopper(kind="medium", seeds=range(4), **kwargs):
    return rollout_dataset(f"mujoco/hopper/{kind}-v0", "Hopper-v5", seeds=list(seeds),
                           info_keys=(), **kwargs)


def test_registry_is_table_2_and_table_14():
    suite = suites.get_suite("sparse-mujoco")
    assert suite.tasks == ("halfcheetah-medium", "walker2d-medium", "hopper-medium",
                           "halfcheetah-medium-expert", "walker2d-medium-expert",
                           "hopper-medium-expert")
    assert mujoco.source_ids("walker2d-medium-expert") == ["mujoco/walker2d/medium-v0",
                                                           "mujoco/walker2d/expert-v0"]
    paper = suite.config("paper")
    assert (paper.k, paper.batch_size, paper.steps, paper.operators, paper.eval_episodes) == (
        100, 64, 15000, "action", 50)
    assert paper.hidden == (1024,) * 3 and suite.config("quick").hidden == (256,) * 3
    assert not suite.stop_on_success and set(mujoco.TABLE13_THRESHOLDS) == set(suite.tasks)


def test_threshold_labels_and_score_hand_computed(root):
    records = hopper()
    returns = np.array([r.rewards.astype(np.float32).sum(dtype=np.float64) for r in records])
    threshold = np.percentile(returns, 75)  # 4 returns: between the 3rd and the 4th largest
    data = mujoco.load("hopper-medium")
    assert data.success.tolist() == (returns > threshold).tolist() and data.success.sum() == 1
    assert mujoco.return_threshold("hopper-medium") == pytest.approx(threshold)
    # sparse rewards: 1 on the last step of the D+ episode, 0 elsewhere
    sparse = np.add.reduceat(data.rewards.numpy(), data.starts.numpy())
    assert sparse.tolist() == data.success.float().tolist() and data.rewards.sum() == 1
    last = int(data.starts[data.success][0] + data.lengths[data.success][0] - 1)
    assert data.rewards[last] == 1
    scored = [EpisodeRecord(0, threshold + 1, False, 9), EpisodeRecord(1, threshold, False, 9),
              EpisodeRecord(2, threshold - 1, False, 9)]
    result = suites.get_suite("sparse-mujoco").score("hopper-medium", scored)
    assert result["score"] == pytest.approx(100 / 3) and result["success_rate"] == (
        pytest.approx(1 / 3))  # strictly above: the episode at the threshold fails
    assert result["return_threshold"] == pytest.approx(threshold)
    assert result["return_threshold_table13"] == 1621.5 and result["episodes"] == 3


def test_medium_expert_is_combined_once_and_atomically(root, monkeypatch):
    hopper("medium")
    hopper("expert", seeds=range(10, 14))
    real_combine = minari.combine_datasets

    def interrupted(datasets, new_id):
        real_combine(datasets, new_id)  # fully written in the temp folder, then interrupted
        raise KeyboardInterrupt

    monkeypatch.setattr(minari, "combine_datasets", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mujoco.load("hopper-medium-expert")
    assert not (root / "mujoco/hopper/medium-expert-v0").exists()
    assert not [p for p in os.listdir(root) if p.startswith(".preforl-tmp")]
    monkeypatch.setattr(minari, "combine_datasets", real_combine)

    data = mujoco.load("hopper-medium-expert")
    assert len(data.lengths) == 8 and data.dataset_id == "mujoco/hopper/medium-expert-v0"
    combined = minari.load_dataset("mujoco/hopper/medium-expert-v0")
    assert combined.spec.combined_datasets == mujoco.source_ids("hopper-medium-expert")
    assert combined.storage.metadata["preforl_derived"]
    stamp = (root / "mujoco/hopper/medium-expert-v0/data/metadata.json").stat().st_mtime_ns
    mujoco.load("hopper-medium-expert")  # cached: not rebuilt
    assert (root / "mujoco/hopper/medium-expert-v0/data/metadata.json").stat().st_mtime_ns == stamp


def test_missing_datasets_are_the_sources_until_combined(root):
    suite = suites.get_suite("sparse-mujoco")
    both = ["mujoco/hopper/medium-v0", "mujoco/hopper/expert-v0"]
    assert suite.missing_datasets("hopper-medium-expert") == both
    hopper("medium")
    assert suite.missing_datasets("hopper-medium-expert") == both[1:]
    assert suite.missing_datasets("hopper-medium") == []
    hopper("expert", seeds=range(10, 14))
    mujoco.load("hopper-medium-expert")  # builds the combined dataset
    shutil.rmtree(root / "mujoco/hopper/expert-v0")
    assert suite.missing_datasets("hopper-medium-expert") == []  # reads the combined one


def test_train_end_to_end_logs_both_thresholds(root, tmp_path):
    hopper()
    out = tmp_path / "run"
    assert main(["train", "--suite", "sparse-mujoco", "--task", "hopper-medium", "--profile",
                 "quick", "--set", "steps=5", "--set", "hidden=32,32", "--set",
                 "eval_episodes=2", "--out", str(out), "--no-progress"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["dataset_id"] == "mujoco/hopper/medium-v0" and result["steps"] == 5
    assert result["eval"]["episodes"] == 2 and 0 <= result["eval"]["score"] <= 100
    assert result["eval"]["return_threshold"] == pytest.approx(
        mujoco.return_threshold("hopper-medium"))
    assert result["eval"]["return_threshold_table13"] == 1621.5
    assert np.isfinite(result["train"]["loss"])


@pytest.mark.parametrize("task, fragment", [
    ("hopper-medium", "minari download mujoco/hopper/medium-v0"),
    ("walker2d-medium-expert",
     "minari download mujoco/walker2d/medium-v0 && minari download mujoco/walker2d/expert-v0"),
])
def test_missing_dataset_names_the_download_command(root, tmp_path, capsys, task, fragment):
    assert main(["train", "--suite", "sparse-mujoco", "--task", task, "--profile", "quick",
                 "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "is not on disk" in err and fragment in err and err.count("\n") == 1
    assert not dataset_exists(mujoco.dataset_id(task))


def test_no_episode_above_the_threshold_is_refused(root):
    zero = lambda obs, rng: np.zeros(3, np.float32)  # noqa: E731
    hopper(seeds=[5, 5, 5, 5], policy=zero)  # identical episodes, identical returns
    with pytest.raises(DatasetError, match="D\\+ is empty"):
        mujoco.load("hopper-medium")


def test_vectorised_evaluation_matches_the_one_env_loop(root):
    hopper()
    assert_matches_one_env_loop(mujoco.env_factory("hopper-medium"), 11, 3, d4rl.eval_seeds(3, seed=2),
                                num_envs=2, jobs=2)
