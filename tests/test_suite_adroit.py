"""Adroit suite: registry, D+ rule, normalized score, evaluation env, missing data, end to end
on tiny Minari datasets made from real AdroitHand rollouts in a temp MINARI_DATASETS_PATH."""

import json
import pickle

import numpy as np
import pytest

from preforl import suites
from preforl.__main__ import main
from preforl.catalog import ADROIT_ENVS
from preforl.data import adroit, d4rl
from preforl.evaluate import EpisodeRecord
from tests.conftest import assert_matches_one_env_loop
from tests.minari_fixtures import rollout_dataset

REFS = {"ref_min_score": -50.0, "ref_max_score": 3000.0}


def door_human(**kwargs):
    kwargs.setdefault("success_episodes", (0, 1))
    kwargs.setdefault("extra_metadata", REFS)
    return rollout_dataset("D4RL/door/human-v2", "AdroitHandDoor-v1", **kwargs)


def test_registry_is_table_1_and_table_10():
    suite = suites.get_suite("adroit")
    assert suite.tasks == adroit.TASKS and len(suite.tasks) == 12
    assert suite.tasks[:3] == ("pen-human", "pen-cloned", "pen-expert")
    assert adroit.dataset_id("relocate-cloned") == "D4RL/relocate/cloned-v2"
    paper = suite.config("paper")
    assert (paper.k, paper.batch_size, paper.steps, paper.lam, paper.alpha, paper.gamma) == (
        64, 20, 15000, 0.5, 0.1, 1.0)
    assert paper.operators == "action+state" and paper.sigma == 0.01 and paper.nprobe == 10
    assert paper.margin == 0.1 and paper.hidden == (1024,) * 3 and paper.eval_episodes == 20
    quick = suite.config("quick")
    assert quick.hidden == (256,) * 3 and quick.k == 64 and quick.operators == "action+state"
    assert not suite.stop_on_success


def test_success_rule_reads_infos_else_the_return(root):
    rollout_dataset("D4RL/door/expert-v2", "AdroitHandDoor-v1", episodes=1, steps=3)
    rule = adroit.success_rule("door-expert")  # no ref scores: D4RL's; eta = their midpoint
    low, high = adroit.D4RL_REF_SCORES["door"]
    episode = type("Ep", (), {})
    episode.infos, episode.rewards = {"success": np.array([0, 0, 1, 0])}, np.zeros(4)
    assert rule(episode)
    episode.infos = {"success": np.zeros(4, bool)}
    assert not rule(episode)
    episode.infos, episode.rewards = None, np.full(4, (low + high) / 8 + 1)
    assert rule(episode)
    episode.rewards = np.full(4, (low + high) / 8 - 1)
    assert not rule(episode)


def test_normalized_score_hand_computed(root):
    door_human()
    assert adroit.reference_scores("door-human") == (-50.0, 3000.0)  # the dataset's own
    records = [EpisodeRecord(0, 1475.0, True, 200), EpisodeRecord(1, 2000.0, False, 200)]
    result = adroit.score("door-human", records)
    assert result["score"] == pytest.approx(100 * (1737.5 + 50) / 3050)
    assert result["success_rate"] == 0.5 and result["return_mean"] == 1737.5
    assert result["episodes"] == 2
    # without reference scores in the dataset: D4RL's published constants
    rollout_dataset("D4RL/pen/expert-v2", "AdroitHandPen-v1", episodes=2, success_episodes=(0,))
    low, high = adroit.D4RL_REF_SCORES["pen"]
    assert adroit.score("pen-expert", [EpisodeRecord(0, high, True, 100)])["score"] == (
        pytest.approx(100.0))
    assert suites.get_suite("adroit").score("pen-expert", [EpisodeRecord(0, low, 0, 1)])[
        "score"] == pytest.approx(0.0)
    assert d4rl.normalized_score([10.0, 30.0], 0.0, 40.0) == pytest.approx(50.0)


def test_dataset_split_and_env_spaces(root):
    door_human()
    data = adroit.load("door-human")
    assert data.success.tolist() == [True, True, False, False]  # D- = the pool of the ↓s op
    assert data.obs_dim == 39 and data.act_dim == 28 and len(data.lengths) == 4
    env = adroit.env_factory("door-human")()
    assert env.observation_space.shape == (data.obs_dim,)
    assert env.action_space.shape == (data.act_dim,)
    env.close()


@pytest.mark.parametrize("env", ADROIT_ENVS)
def test_evaluation_env_is_the_datasets_own(root, env):
    rollout_dataset(f"D4RL/{env}/cloned-v2", adroit.ENV_IDS[env], episodes=2, steps=5,
                    env_kwargs={"reward_type": "sparse"}, success_episodes=(0,))
    factory = adroit.env_factory(f"{env}-cloned")
    made = pickle.loads(pickle.dumps(factory))()  # picklable, for Ray workers
    assert made.spec.id == adroit.ENV_IDS[env] and made.spec.kwargs["reward_type"] == "sparse"
    assert made.observation_space.shape == (adroit.load(f"{env}-cloned").obs_dim,)
    made.close()


@pytest.mark.parametrize("task", ["door-human", "pen-expert"])  # pen-expert: no D-, ↓s pool = D
def test_train_end_to_end_with_both_operators(root, tmp_path, task):
    env, kind = adroit.split(task)
    rollout_dataset(adroit.dataset_id(task), adroit.ENV_IDS[env], extra_metadata=REFS,
                    success_episodes=(0, 1) if kind == "human" else (0, 1, 2, 3))
    out = tmp_path / "run"
    assert main(["train", "--suite", "adroit", "--task", task, "--profile", "quick",
                 "--set", "steps=5", "--set", "hidden=32,32", "--set", "eval_episodes=2",
                 "--out", str(out), "--no-progress"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["dataset_id"] == adroit.dataset_id(task) and result["steps"] == 5
    assert result["config"]["operators"] == "action+state" and result["config"]["k"] == 64
    assert result["eval"]["episodes"] == 2 and np.isfinite(result["eval"]["score"])
    expected = 100 * (result["eval"]["return_mean"] + 50) / 3050
    assert result["eval"]["score"] == pytest.approx(expected)
    assert np.isfinite(result["train"]["loss"])


def test_missing_dataset_names_the_download_command(root, tmp_path, capsys):
    assert main(["train", "--suite", "adroit", "--task", "hammer-expert", "--profile", "quick",
                 "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "'D4RL/hammer/expert-v2' is not on disk" in err
    assert "minari download D4RL/hammer/expert-v2" in err and err.count("\n") == 1


def test_no_successful_trajectory_is_refused(root, tmp_path, capsys):
    door_human(success_episodes=())
    assert main(["train", "--suite", "adroit", "--task", "door-human", "--profile", "quick",
                 "--out", str(tmp_path / "run")]) == 2
    assert "no successful trajectory" in capsys.readouterr().err


def test_vectorised_evaluation_matches_the_one_env_loop(root):
    door_human()
    assert_matches_one_env_loop(adroit.env_factory("door-human"), 39, 28, d4rl.eval_seeds(3, seed=1),
                                num_envs=2)


def test_door_reward_differs_from_d4rl_by_the_sign_of_its_hand_term():
    """What adroit.py says of gymnasium-robotics' notice, against D4RL's door reward (mj_envs
    door_v0: -0.1 * palm-handle distance, -0.1 * (hinge - 1.57)^2, -1e-5 * |qvel|^2, bonuses of
    2, 8 and 10 past 0.2, 1.0 and 1.35 rad), computed here from the env's state."""
    import gymnasium as gym

    env = gym.make("AdroitHandDoor-v1")
    door = env.unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        _, reward, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        distance = np.linalg.norm(door.data.site_xpos[door.grasp_site_id]
                                  - door.data.site_xpos[door.handle_site_id])
        hinge = float(door.data.qpos[door.door_hinge_addrs])
        d4rl_reward = (-0.1 * distance - 0.1 * (hinge - 1.57) ** 2
                       - 1e-5 * np.sum(door.data.qvel ** 2)
                       + 2 * (hinge > 0.2) + 8 * (hinge > 1.0) + 10 * (hinge > 1.35))
        assert reward == pytest.approx(d4rl_reward + 0.2 * distance, abs=1e-9)
    env.close()
