"""Maze2D: the planner, goal counting, generated datasets, CPL relabelling and the suite end to end."""

import json
import os
import shutil

import minari
import numpy as np
import pytest

from preforl.__main__ import main
from preforl.data import maze2d
from preforl.data.maze_planner import MazePlanner, WaypointController
from preforl.errors import DatasetError
from preforl.evaluate import EpisodeRecord
from preforl.scoring import goals_score
from preforl.suites import get_suite

GOALS = 6  # tiny datasets: a few reached goals


def _teleport(env, xy):
    point = env.unwrapped.point_env
    point.set_state(np.asarray(xy, dtype=np.float64), np.zeros(2))


# --- planner ----------------------------------------------------------------------------------

def test_bfs_paths_follow_the_maze():
    env = maze2d.make_eval_env("umaze")
    planner = MazePlanner(env.unwrapped.maze)
    env.close()
    # the U: top row left to right, down the right column, bottom row right to left
    assert planner.path((1, 1), (3, 1)) == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert planner.distances((3, 1))[1, 1] == 6 and planner.distances((3, 1))[2, 1] == -1
    assert planner.path((2, 3), (2, 3)) == [(2, 3)]
    with pytest.raises(ValueError):
        planner.distances((2, 1))  # a wall


@pytest.mark.parametrize("task", maze2d.TASKS)
def test_controller_reaches_far_goals_from_the_start(task):
    """Without noise, from the fixed start to the farthest cell and back to the start."""
    env = maze2d.make_eval_env(task, max_episode_steps=4000)
    base = env.unwrapped
    planner = MazePlanner(base.maze)
    start = maze2d.START_CELLS[task]
    dist = planner.distances(start)
    far = tuple(int(v) for v in np.unravel_index(dist.argmax(), dist.shape))
    controller = WaypointController(planner)
    obs, _ = env.reset(seed=0, options={"reset_cell": np.array(start), "goal_cell": np.array(far)})
    steps_per_goal, steps, targets = [], 0, [far, start]
    while targets:
        obs, reward, _, truncated, info = env.step(controller.action(obs[:4], obs[4:6]))
        steps += 1
        assert not truncated, f"{task}: goal {targets[0]} not reached in {steps} steps"
        if reward:
            steps_per_goal.append(steps)
            targets.pop(0)
            if targets:  # put the next goal where the test wants it
                base.goal = planner.center(targets[0])
                obs[4:6] = base.goal
            steps = 0
    assert len(steps_per_goal) == 2 and info["goals_reached"] == 2
    assert max(steps_per_goal) < 60 * int(dist.max())  # well under a minute of sim per cell
    env.close()


@pytest.mark.parametrize("task", maze2d.TASKS)
def test_noisy_planner_run_reaches_every_goal(task):
    records = maze2d.generate(task, 4, seed=1)
    assert len(records) == 4
    for rec in records:
        assert rec.infos["success"][-1] and rec.rewards[-1] == 1.0
        assert not rec.infos["success"][:-1].any() and rec.rewards[:-1].sum() == 0
        goal = rec.observations["desired_goal"]
        assert np.allclose(goal, goal[0])  # one goal per trajectory
        final = rec.observations["achieved_goal"][-1]
        assert np.linalg.norm(final - goal[-1]) <= maze2d.GOAL_RADIUS


# --- goal counting and score --------------------------------------------------------------------

def test_goal_counting_rule_hand_computed():
    # reset_target: every success step moved the goal -> each one is a new goal
    assert maze2d.count_goal_contacts([False, True, False, True, True],
                                      [False, True, False, True, True]) == 3
    # a goal that stays put (reset_target=False): a stay at the goal counts once, a return twice
    assert maze2d.count_goal_contacts([False, True, True, True, False, True],
                                      [False] * 6) == 2
    assert maze2d.count_goal_contacts([True, True], [False, False]) == 1
    # moved goal reached again straight away (a new goal one step later) counts again
    assert maze2d.count_goal_contacts([True, True, True], [True, False, False]) == 2


def test_goal_counting_env_resampled_goals():
    env = maze2d.make_eval_env("umaze")
    obs, info = env.reset(seed=5)
    assert info["goals_reached"] == 0 and obs.shape == (6,)
    base = env.unwrapped
    total, goals = 0.0, []
    for _ in range(3):  # 3 contacts with 3 successive goals
        goals.append(np.array(base.goal))
        _teleport(env, base.goal)
        obs, reward, _, _, info = env.step(np.zeros(2, dtype=np.float32))
        total += reward
        assert reward == 1.0 and info["env_reward"] == 1.0
        assert not np.allclose(base.goal, goals[-1])  # resampled on contact
        assert np.allclose(obs[4:6], base.goal)  # the new goal is in the observation at once
        assert np.linalg.norm(obs[:2] - base.goal) > maze2d.GOAL_RADIUS
        # staying where the old goal was is no contact
        obs, reward, _, _, info = env.step(np.zeros(2, dtype=np.float32))
        total += reward
        assert reward == 0.0
    assert total == 3 and info["goals_reached"] == 3
    env.close()


def test_goal_counting_with_a_goal_that_stays():
    """reset_target=False: the env pays 1 per step at the goal; the wrapper counts one goal."""
    import gymnasium as gym

    env = maze2d.GoalCounting(gym.make("PointMaze_UMaze-v3", continuing_task=True,
                                       reset_target=False), maze2d.START_CELLS["umaze"])
    env.reset(seed=0)
    _teleport(env, env.unwrapped.goal)
    rewards, env_rewards = [], []
    for _ in range(3):
        _, reward, _, _, info = env.step(np.zeros(2, dtype=np.float32))
        rewards.append(reward)
        env_rewards.append(info["env_reward"])
    assert env_rewards == [1.0, 1.0, 1.0] and rewards == [1.0, 0.0, 0.0]
    assert info["goals_reached"] == 1
    env.close()


def test_fixed_start_and_seeded_first_goal():
    env = maze2d.make_eval_env("medium")
    base = env.unwrapped
    start = base.maze.cell_rowcol_to_xy(np.array(maze2d.START_CELLS["medium"]))
    firsts = []
    for seed in maze2d.eval_seeds(8, 0):
        obs, _ = env.reset(seed=seed)
        assert np.abs(obs[:2] - start).max() <= 0.25 + 1e-9 and np.allclose(obs[2:4], 0)
        assert tuple(base.maze.cell_xy_to_rowcol(obs[4:6])) != maze2d.START_CELLS["medium"]
        firsts.append(obs.copy())
    again, _ = env.reset(seed=maze2d.eval_seeds(1, 0)[0])
    assert np.array_equal(again, firsts[0])
    assert len({tuple(f[4:6]) for f in firsts}) > 1
    env.close()
    assert set(maze2d.eval_seeds(3, 1)).isdisjoint(maze2d.eval_seeds(3, 0))


def test_goals_score_hand_computed():
    records = [EpisodeRecord(0, 0.0, False, 300), EpisodeRecord(1, 2.0, True, 300),
               EpisodeRecord(2, 3.0, True, 300), EpisodeRecord(3, 1.0, True, 300)]
    score = goals_score(records)
    assert score["score"] == pytest.approx(1.5) and score["goals_mean"] == pytest.approx(1.5)
    assert score["success_rate"] == pytest.approx(0.75) and score["episodes"] == 4
    assert np.isnan(goals_score([])["score"])


def test_suite_evaluation_counts_goals_over_full_episodes():
    import torch

    from preforl.evaluate import evaluate_policy
    from preforl.policy import MLPPolicy

    suite = get_suite("maze2d")
    policy = MLPPolicy(6, 2, (8,), kind="fixed_var", action_low=-torch.ones(2),
                       action_high=torch.ones(2))
    records = evaluate_policy(policy, suite.env_factory("umaze"), suite.eval_seeds("umaze", 0, 3),
                              num_envs=2, stop_on_success=suite.stop_on_success)
    assert [r.length for r in records] == [maze2d.MAX_EPISODE_STEPS["umaze"]] * 3
    assert all(r.episode_return == int(r.episode_return) >= 0 for r in records)


def test_the_run_evaluates_on_the_suites_number_of_lockstep_envs(monkeypatch):
    import preforl.run
    from preforl.config import TrainConfig

    calls = []

    def fake_evaluate_policy(policy, make_env, seeds, **options):
        calls.append((len(seeds), options["num_envs"], options["precision"]))
        return [EpisodeRecord(seed, 1.0, True, 10) for seed in seeds]

    monkeypatch.setattr(preforl.run, "evaluate_policy", fake_evaluate_policy)
    suite = get_suite("maze2d")
    config = TrainConfig(eval_episodes=50, precision="bf16")
    score = preforl.run.evaluator(suite, "umaze", config)(policy=None)
    assert calls == [(50, suite.eval_envs, "bf16")] and suite.eval_envs == 25
    assert score["score"] == 1.0


# --- datasets -----------------------------------------------------------------------------------

def test_tiny_dataset_loads_as_d_plus_with_the_right_shapes(root):
    did = maze2d.collect("umaze", GOALS, progress=False)
    assert did == maze2d.dataset_id("umaze", GOALS) == f"maze2d/umaze/planner-n{GOALS}-s0-a50-v0"
    data = maze2d.load("umaze", GOALS)
    assert data.obs_dim == 6 and data.act_dim == 2 and len(data.lengths) == GOALS
    assert bool(data.success.all()) and len(data.negative) == 0
    assert data.rewards.sum().item() == GOALS
    ends = data.starts + data.lengths - 1
    assert (data.rewards[ends] == 1).all()
    assert data.action_low.tolist() == [-1, -1] and data.action_high.tolist() == [1, 1]
    raw = minari.load_dataset(did)
    assert raw.total_episodes == GOALS and raw.recover_environment().spec.kwargs["reset_target"]
    episodes = list(raw.iterate_episodes())
    for prev, nxt in zip(episodes, episodes[1:], strict=False):
        # the next trajectory starts where the goal was reached, with the new goal
        assert np.array_equal(prev.observations["observation"][-1], nxt.observations["observation"][0])
        assert not np.allclose(prev.observations["desired_goal"][-1],
                               nxt.observations["desired_goal"][0])
        assert prev.truncations[-1] and not prev.terminations.any()
    # cached: the same id comes back without a new run
    assert maze2d.collect("umaze", GOALS, progress=False) == did


def test_relabelled_cpl_variant_has_failures(root):
    maze2d.collect("umaze", GOALS, progress=False)
    plain = maze2d.load("umaze", GOALS)
    cpl = maze2d.load_relabelled("umaze", GOALS)
    assert cpl.dataset_id == f"{plain.dataset_id}+relabel33pct-s0"
    assert len(cpl.negative) == 2 and len(cpl.positive) == GOALS - 2
    assert np.array_equal(cpl.observations[:, :4], plain.observations[:, :4])
    assert np.array_equal(cpl.actions, plain.actions)
    for i in cpl.negative.tolist():
        rows = cpl.rows(cpl.negative[cpl.negative == i])
        obs = cpl.observations[rows].numpy()
        old = plain.observations[rows].numpy()
        assert np.allclose(obs[:, 4:6], obs[0, 4:6]) and not np.allclose(obs[0, 4:6], old[0, 4:6])
        assert np.linalg.norm(obs[:, :2] - obs[0, 4:6], axis=1).min() > maze2d.RELABEL_CLEARANCE
        assert cpl.rewards[rows].sum() == 0
    for i in cpl.positive.tolist():
        rows = cpl.rows(cpl.positive[cpl.positive == i])
        assert np.array_equal(cpl.observations[rows], plain.observations[rows])
    again = maze2d.load_relabelled("umaze", GOALS)
    assert np.array_equal(again.observations, cpl.observations)


def test_the_relabelled_variant_has_a_digest_of_its_base_files_and_its_name(root):
    """A sweep trial logs its dataset's digest: the variant has no files of its own (campaign
    cpu's CPL trials failed asking to download it), so it hashes its base's, then its name."""
    import hashlib

    from preforl.data import minari_store

    did = maze2d.collect("umaze", GOALS, progress=False)
    variant = maze2d.load_relabelled("umaze", GOALS).dataset_id
    data = minari_store.dataset_path(did) / "data"
    files = sorted(p for p in data.rglob("*") if p.is_file())
    expected = hashlib.sha256(b"".join(
        [f.relative_to(data).as_posix().encode() + b"\0" + f.read_bytes() for f in files]
        + [b"\0variant\0relabel33pct-s0"])).hexdigest()[:16]
    assert minari_store.dataset_digest(variant) == expected
    assert minari_store.dataset_digest(did) != expected
    shutil.rmtree(minari_store.dataset_path(did))
    with pytest.raises(DatasetError, match=f"'{did}' is not on disk"):  # the base, to collect
        minari_store.dataset_digest(variant)


def test_missing_dataset_names_the_collect_command(root):
    from preforl.errors import DatasetError

    with pytest.raises(DatasetError) as err:
        maze2d.load("large", 7)
    assert "python -m preforl collect --suite maze2d --task large --episodes 7" in str(err.value)


@pytest.mark.parametrize("where", ["before_write", "after_create"])
def test_interrupted_generation_leaves_nothing(root, monkeypatch, where):
    real = minari.create_dataset_from_buffers

    def broken(*args, **kwargs):
        if where == "after_create":
            real(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(minari, "create_dataset_from_buffers", broken)
    did = maze2d.dataset_id("umaze", 2)
    with pytest.raises(KeyboardInterrupt):
        maze2d.collect("umaze", 2, progress=False)
    assert not (root / did).exists() and not list(root.glob(".preforl-tmp-*"))
    assert os.environ["MINARI_DATASETS_PATH"] == str(root)
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert maze2d.collect("umaze", 2, progress=False) == did
    assert minari.load_dataset(did).total_episodes == 2


# --- command line ---------------------------------------------------------------------------------

def test_collect_command(root, capsys):
    assert main(["collect", "--suite", "maze2d", "--task", "umaze", "--episodes", "3"]) == 0
    did = capsys.readouterr().out.strip().splitlines()[-1]
    assert did == maze2d.dataset_id("umaze", 3)
    assert minari.load_dataset(did).total_episodes == 3


@pytest.fixture(scope="module")
def default_root(tmp_path_factory):
    """One datasets folder for the end-to-end runs: the suite's default dataset (1000 goals,
    about 10 s to generate here) is made once, by the first run."""
    return tmp_path_factory.mktemp("maze2d-default") / "datasets"


@pytest.mark.parametrize("algo", ["preforl", "cpl"])
def test_train_command_end_to_end(default_root, tmp_path, monkeypatch, algo):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(default_root))
    out = tmp_path / algo
    argv = ["train", "--suite", "maze2d", "--task", "umaze", "--algo", algo, "--profile", "quick",
            "--set", "steps=5", "--set", "hidden=32,32", "--set", "eval_episodes=2",
            "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    result = json.loads((out / "result.json").read_text())
    expected = maze2d.dataset_id("umaze") + ("+relabel33pct-s0" if algo == "cpl" else "")
    assert result["dataset_id"] == expected and result["steps"] == 5
    assert result["config"]["k"] == 100 and result["config"]["algo"] == algo
    assert result["eval"]["episodes"] == 2 and result["eval"]["score"] >= 0
    assert np.isfinite(result["train"]["loss"])
