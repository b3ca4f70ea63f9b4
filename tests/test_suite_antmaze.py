"""AntMaze suite: registry, flattened goal observations in data and evaluation, missing data,
end to end on tiny Minari datasets made from real AntMaze_UMaze-v4 rollouts in a temp
MINARI_DATASETS_PATH."""

import json
import pickle

import numpy as np
import pytest

from preforl import suites
from preforl.__main__ import main
from preforl.data import antmaze, d4rl
from tests.conftest import assert_matches_one_env_loop
from tests.minari_fixtures import rollout_dataset

pytestmark = pytest.mark.filterwarnings("ignore:.*AntMaze_UMaze-v4 is out of date")
CONTINUING = {"continuing_task": True, "reset_target": False}  # as Minari recorded them


def umaze_diverse(**kwargs):
    kwargs.setdefault("success_episodes", (0,))
    return rollout_dataset("D4RL/antmaze/umaze-diverse-v2", "AntMaze_UMaze-v4",
                           env_kwargs=CONTINUING, **kwargs)


def test_registry_is_table_9():
    suite = suites.get_suite("antmaze")
    assert suite.tasks == ("umaze-diverse", "large-play", "large-diverse")
    assert antmaze.dataset_id("large-play") == "D4RL/antmaze/large-play-v2"
    paper = suite.config("paper")
    assert (paper.k, paper.batch_size, paper.steps, paper.operators, paper.eval_episodes) == (
        100, 64, 15000, "action", 100)
    assert suite.stop_on_success and suite.config("quick").hidden == (256,) * 3
    assert suite.score("umaze-diverse", [])["episodes"] == 0


def test_observations_flattened_alike_in_data_and_evaluation(root):
    records = umaze_diverse()
    data = antmaze.load("umaze-diverse")
    assert data.obs_dim == 27 + 2 and data.success.tolist() == [True, False, False, False]
    first = records[0].observations
    expected = np.concatenate([first["observation"][0], first["desired_goal"][0]])
    np.testing.assert_allclose(data.observations[0].numpy(), expected, rtol=1e-6)
    env = pickle.loads(pickle.dumps(antmaze.env_factory("umaze-diverse")))()
    obs, _ = env.reset(seed=records[0].seed)
    assert env.observation_space.shape == obs.shape == (29,)
    np.testing.assert_allclose(obs, expected, rtol=1e-6)  # same seed, same start and goal
    assert env.spec.kwargs["continuing_task"] and env.spec.max_episode_steps == 700
    env.close()


def test_train_end_to_end(root, tmp_path):
    umaze_diverse()
    out = tmp_path / "run"
    assert main(["train", "--suite", "antmaze", "--task", "umaze-diverse", "--profile", "quick",
                 "--set", "steps=5", "--set", "hidden=32,32", "--set", "eval_episodes=2",
                 "--out", str(out), "--no-progress"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["dataset_id"] == "D4RL/antmaze/umaze-diverse-v2" and result["steps"] == 5
    assert result["eval"]["episodes"] == 2 and result["eval"]["score"] in (0.0, 50.0, 100.0)
    assert np.isfinite(result["train"]["loss"])


def test_missing_dataset_names_the_download_command(root, tmp_path, capsys):
    assert main(["train", "--suite", "antmaze", "--task", "large-diverse", "--profile", "quick",
                 "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "minari download D4RL/antmaze/large-diverse-v2" in err and err.count("\n") == 1


def test_vectorised_evaluation_matches_the_one_env_loop(root):
    umaze_diverse()
    assert_matches_one_env_loop(antmaze.env_factory("umaze-diverse"), 29, 8, d4rl.eval_seeds(3, seed=0),
                                num_envs=2, stop_on_success=True)
