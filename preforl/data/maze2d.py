"""Maze2D (umaze, medium, large): planner-generated datasets and the continuing-task evaluation.

Environments. gymnasium-robotics' ``PointMaze_UMaze-v3`` / ``PointMaze_Medium-v3`` /
``PointMaze_Large-v3`` (sparse reward: 1 while the ball is within 0.45 of the goal). Both data
and evaluation use ``continuing_task=True, reset_target=True``: reaching the goal does not end the
episode, the env draws a new goal (a random free cell, uniform +-0.25 jitter, at least 0.45 from
the ball) right after the step that reached it. Observations are the dict's ``observation``
(x, y, vx, vy) then ``desired_goal`` (gx, gy): the 6-d vector of ``flatten_observations``.

Datasets (D4RL's scheme). One long run per dataset: ``reset(seed=seed)`` places the ball and the
first goal at random, then ``maze_planner.WaypointController`` (BFS over the grid, PD control
with kp=10, kd=-1, waypoint switch at 0.1) drives to the current goal, with N(0, ``noise``^2)
noise (D4RL's 0.5) added to every action and the sum clipped to [-1, 1]; the noise comes from
``np.random.default_rng([seed, 1])``. Each reached goal closes a trajectory: its last step is
the contact (reward 1, ``infos["success"]`` True, truncation True, termination False, as in
D4RL's timeouts) and the next trajectory starts from the same state with the new goal. The
dataset is sized by goals reached (``episodes``, the CLI's ``--episodes``; default
``DEFAULT_GOALS`` = 1000 per maze, about 0.09M / 0.18M / 0.25M steps for umaze / medium /
large, against D4RL's 1M / 2M / 4M, which is more than the paper's 500 gradient steps can use).
A trajectory still short of its goal after ``max_traj_steps`` steps (default 10x the maze's
evaluation horizon; the planner has not needed it) is kept as a failure and the env is reset.
Success = any ``infos["success"]``, so every trajectory is in D+.

Ids encode every setting that changes the data:
``maze2d/<task>/planner-n<goals>-s<seed>-a<noise in hundredths>-v0`` (noise 0.5: ``a50``);
``collect`` caches (an id on disk is returned without rollouts) and writes atomically
(``minari_store.write_dataset``).

CPL's failures (paper section 4). ``load_relabelled`` relabels the goal of a random subset of the
trajectories (``fraction``, default 1/3, chosen with ``np.random.default_rng(relabel_seed)``): the
desired_goal columns of every step get a new goal, a random free cell other than the original
goal's, jittered like the env's goals and more than ``RELABEL_CLEARANCE`` (0.5) from every
position of the trajectory, so the trajectory never touches it. Their rewards become 0 and they
form D-; the other trajectories keep their goals and form D+. The relabelling is a load-time
variant of the same Minari dataset (nothing extra on disk), with id
``<id>+relabel<percent>pct-s<seed>``;
the suite uses it only for algo=cpl.

Evaluation (paper section 4). ``make_eval_env(task)``: the continuing env with the maze's
``MAX_EPISODE_STEPS`` (300 / 600 / 800), a fixed start cell ``START_CELLS`` = (1, 1) in all three
mazes (the reset cell of D4RL's fixed-start mazes with these layouts, AntMaze's U_MAZE, BIG_MAZE
and HARDEST_MAZE; the env adds its +-0.25 jitter), and a first goal in a random other free cell
(drawn from ``reset(seed=...)``'s seed). ``GoalCounting`` returns the 6-d observation and a reward
of 1 exactly on goal contacts (``is_contact``), so an episode's return is its number of goals
reached; ``info["goals_reached"]`` holds the running count and ``info["env_reward"]`` the env's.
The env builds a step's observation before it moves the goal; the wrapper puts the new goal in
it, as the datasets' next trajectory starts with it.
"""

from __future__ import annotations

import importlib.metadata
import math
from collections.abc import Mapping, Sequence
from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from preforl.catalog import MAZE2D_TASKS as TASKS
from preforl.data import robotics  # noqa: F401  (registers the envs)
from preforl.data.maze_planner import KD, KP, SWITCH_RADIUS, Cell, MazePlanner, WaypointController
from preforl.data.minari_store import (
    MinariEpisode,
    dataset_exists,
    flatten_observations,
    load_trajectories,
    success_from_infos,
    write_dataset,
)
from preforl.data.seeds import eval_seeds as eval_seeds  # re-exported: the shared range
from preforl.data.trajectories import DatasetError, Episode, TrajectoryDataset

__all__ = ["GOAL_RADIUS", "GoalCounting", "MAX_EPISODE_STEPS", "RELABEL_CLEARANCE", "START_CELLS",
           "TASKS", "collect", "collect_hint", "count_goal_contacts", "dataset_id", "env_id",
           "eval_seeds", "generate", "is_contact", "load", "load_relabelled", "make_eval_env",
           "relabel", "relabel_goal"]

ENV_IDS = {"umaze": "PointMaze_UMaze-v3", "medium": "PointMaze_Medium-v3",
           "large": "PointMaze_Large-v3"}
MAX_EPISODE_STEPS = {"umaze": 300, "medium": 600, "large": 800}
START_CELLS: dict[str, Cell] = {"umaze": (1, 1), "medium": (1, 1), "large": (1, 1)}
ENV_KWARGS = {"continuing_task": True, "reset_target": True}
GOAL_RADIUS = 0.45  # the env's contact distance (compute_reward, update_goal)
DEFAULT_GOALS = 1000
NOISE = 0.5
RELABEL_FRACTION = 1 / 3
RELABEL_CLEARANCE = 0.5


def env_id(task: str) -> str:
    if task not in TASKS:
        raise DatasetError(f"unknown Maze2D task {task!r}; valid tasks: {', '.join(TASKS)}")
    return ENV_IDS[task]


# --- evaluation ------------------------------------------------------------------------------

def is_contact(success: bool, goal_changed: bool, previous_success: bool) -> bool:
    """One step's goal contact: the ball is at the goal (``success``) and either the env moved
    the goal on this step (reset_target) or the ball was not at this goal on the previous step.
    With ``reset_target=True`` every success step is a contact; with a goal that stays put, a
    stay of several steps at the goal counts once."""
    return bool(success) and (bool(goal_changed) or not previous_success)


def count_goal_contacts(success: Sequence[bool], goal_changed: Sequence[bool]) -> int:
    """Goals reached in an episode, from per-step ``info["success"]`` and goal-moved flags."""
    count, previous = 0, False
    for hit, changed in zip(success, goal_changed, strict=True):
        count += is_contact(hit, changed, previous)
        previous = bool(hit) and not changed  # a moved goal is at least 0.45 away
    return count


class GoalCounting(gym.Wrapper):
    """Flat 6-d observations, a fixed start cell, and reward 1 per goal contact (module doc)."""

    def __init__(self, env: gym.Env, start_cell: Cell | None = None) -> None:
        super().__init__(env)
        box: Any = env.observation_space  # a Dict of Boxes (observation, desired_goal, ...)
        low = np.concatenate([box["observation"].low, box["desired_goal"].low])
        high = np.concatenate([box["observation"].high, box["desired_goal"].high])
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float64)
        self.start_cell = start_cell
        self.planner = MazePlanner(cast(Any, env.unwrapped).maze)  # a PointMazeEnv (untyped)
        self._rng = np.random.default_rng()
        self.goals_reached = 0
        self._previous_success = False

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng([int(seed), 2])
        if options is None and self.start_cell is not None:
            cells = [c for c in self.planner.free_cells if c != self.start_cell]
            goal = cells[int(self._rng.integers(len(cells)))]
            options = {"reset_cell": np.array(self.start_cell), "goal_cell": np.array(goal)}
        obs, info = self.env.reset(seed=seed, options=options)
        self.goals_reached = 0
        self._previous_success = bool(info.get("success", False))
        info["goals_reached"] = 0
        return flatten_observations(obs), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        base: Any = self.env.unwrapped  # a PointMazeEnv (gymnasium_robotics: untyped)
        goal_before = np.array(base.goal, copy=True)
        obs, reward, terminated, truncated, info = self.env.step(action)
        changed = not np.array_equal(base.goal, goal_before)
        success = bool(info.get("success", False))
        contact = is_contact(success, changed, self._previous_success)
        self._previous_success = success and not changed
        self.goals_reached += contact
        info["goals_reached"] = self.goals_reached
        info["env_reward"] = float(reward)
        # the env computes the observation before it moves the goal: show the new goal at once
        obs = {**obs, "desired_goal": np.array(base.goal, copy=True)}
        return flatten_observations(obs), float(contact), terminated, truncated, info


def make_eval_env(task: str, max_episode_steps: int | None = None) -> gym.Env:
    """The evaluation env of ``task`` (continuing, goal resampled on contact, fixed start)."""
    env = gym.make(env_id(task), **ENV_KWARGS,
                   max_episode_steps=max_episode_steps or MAX_EPISODE_STEPS[task])
    return GoalCounting(env, START_CELLS[task])


# --- data generation -------------------------------------------------------------------------

def dataset_id(task: str, episodes: int = DEFAULT_GOALS, seed: int = 0, noise: float = NOISE) -> str:
    """``maze2d/<task>/planner-n<goals>-s<seed>-a<noise in hundredths>-v0`` (Minari ids allow no
    dots: noise 0.5 is ``a50``)."""
    env_id(task)
    hundredths = round(noise * 100)
    if noise < 0 or not math.isclose(hundredths, noise * 100, abs_tol=1e-9):
        raise ValueError(f"noise must be >= 0 and a multiple of 0.01, got {noise}")
    return f"maze2d/{task}/planner-n{episodes}-s{seed}-a{hundredths}-v0"


def collect_hint(task: str, episodes: int = DEFAULT_GOALS, seed: int = 0,
                 noise: float = NOISE) -> str:
    hint = f"python -m preforl collect --suite maze2d --task {task} --episodes {episodes}"
    if seed:
        hint += f" --seed {seed}"
    if noise != NOISE:
        hint += (f" (or in Python: preforl.data.maze2d.collect({task!r}, {episodes}, seed={seed}, "
                 f"noise={noise}))")
    return hint


class _Trajectory:
    def __init__(self, obs: Mapping[str, np.ndarray]) -> None:
        self.observations: dict[str, list[np.ndarray]] = {k: [np.array(v)] for k, v in obs.items()}
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.success: list[bool] = []

    def add(self, action: np.ndarray, obs: Mapping[str, np.ndarray], reward: SupportsFloat,
            success: bool) -> None:
        self.actions.append(action)
        for key, value in obs.items():
            self.observations[key].append(np.array(value))
        self.rewards.append(float(reward))
        self.success.append(bool(success))

    def record(self, seed: int | None) -> MinariEpisode:
        n = len(self.actions)
        truncations = np.zeros(n, dtype=bool)
        truncations[-1] = True
        return MinariEpisode(
            {k: np.asarray(v) for k, v in self.observations.items()}, np.asarray(self.actions),
            np.asarray(self.rewards), np.zeros(n, dtype=bool), truncations,
            {"success": np.asarray(self.success, dtype=bool)}, seed)


def generate(task: str, goals: int, *, seed: int = 0, noise: float = NOISE,
             max_traj_steps: int | None = None, progress: bool = False) -> list[MinariEpisode]:
    """The trajectories of one planner run (see the module docstring)."""
    if goals < 1 or noise < 0:
        raise ValueError(f"need goals >= 1 and noise >= 0, got {goals}, {noise}")
    cap = max_traj_steps or 10 * MAX_EPISODE_STEPS[task]
    env = gym.make(env_id(task), **ENV_KWARGS)
    base: Any = env.unwrapped  # no time limit: one continuing run (a PointMazeEnv, untyped)
    rng = np.random.default_rng([int(seed), 1])
    controller = WaypointController(base.maze)
    records: list[MinariEpisode] = []
    try:
        obs, _ = base.reset(seed=int(seed))
        traj, reached, steps = _Trajectory(obs), 0, 0
        bar = tqdm(total=goals, desc=f"collect maze2d {task}", unit="goal", disable=not progress)
        while reached < goals:
            action = controller.action(obs) + noise * rng.standard_normal(2)
            action = np.clip(action, -1.0, 1.0).astype(env.action_space.dtype)
            obs, reward, _, _, info = base.step(action)
            traj.add(action, obs, reward, info["success"])
            steps += 1
            if info["success"]:  # the env has drawn the next goal already
                records.append(traj.record(seed))
                reached += 1
                bar.update()
                bar.set_postfix(steps=steps, refresh=False)
                obs = {**obs, "desired_goal": np.array(base.goal, copy=True)}
                traj = _Trajectory(obs)
            elif len(traj.actions) >= cap:
                records.append(traj.record(seed))
                obs, _ = base.reset()
                controller.reset()
                traj = _Trajectory(obs)
        bar.close()
    finally:
        env.close()
    return records


def collect(
    task: str,
    episodes: int = DEFAULT_GOALS,
    *,
    seed: int = 0,
    noise: float = NOISE,
    max_traj_steps: int | None = None,
    progress: bool = True,
) -> str:
    """Generates the planner dataset of ``task`` with ``episodes`` goals (cached) and returns
    its id."""
    did = dataset_id(task, episodes, seed, noise)
    if dataset_exists(did):
        return did
    records = generate(task, episodes, seed=seed, noise=noise, max_traj_steps=max_traj_steps,
                       progress=progress)
    env = gym.make(env_id(task), **ENV_KWARGS)
    try:
        failures = sum(not r.infos["success"].any() for r in records)
        steps = sum(len(r.actions) for r in records)
        write_dataset(
            did, records, env_id=env_id(task), env_kwargs=ENV_KWARGS,
            observation_space=env.observation_space, action_space=env.action_space,
            description=(
                f"Maze2D {task} ({env_id(task)}, continuing, goal resampled on contact): one run "
                f"of a BFS waypoint planner + PD controller (kp={KP}, kd={KD}, switch "
                f"{SWITCH_RADIUS}) with N(0, {noise}^2) action noise, reset seed {seed}; each "
                f"reached goal closes a trajectory ({episodes} goals, {steps} steps). Success = "
                f"any infos['success']."),
            algorithm_name="preforl.data.maze_planner.WaypointController",
            requirements=[f"gymnasium-robotics=={importlib.metadata.version('gymnasium-robotics')}",
                          f"mujoco=={importlib.metadata.version('mujoco')}"],
            extra_metadata={"task": task, "goals": episodes, "seed": seed, "noise": noise,
                            "kp": KP, "kd": KD, "switch_radius": SWITCH_RADIUS,
                            "max_traj_steps": max_traj_steps or 10 * MAX_EPISODE_STEPS[task],
                            "failed_trajectories": failures, "total_steps": steps},
        )
    finally:
        env.close()
    return did


def load(task: str, episodes: int = DEFAULT_GOALS, seed: int = 0,
         noise: float = NOISE) -> TrajectoryDataset:
    """The generated dataset (all reached goals in D+); missing -> ``DatasetError`` with hint."""
    return load_trajectories(dataset_id(task, episodes, seed, noise), success_from_infos,
                             missing_hint=collect_hint(task, episodes, seed, noise))


# --- CPL's relabelled failures ---------------------------------------------------------------

def _episodes(dataset: TrajectoryDataset) -> list[Episode]:
    obs, act, rew = (t.numpy() for t in (dataset.observations, dataset.actions, dataset.rewards))
    return [Episode(obs[s:s + n], act[s:s + n], rew[s:s + n], bool(ok)) for s, n, ok in
            zip(dataset.starts.tolist(), dataset.lengths.tolist(), dataset.success.tolist(),
                strict=True)]


def relabel_goal(planner: MazePlanner, positions: np.ndarray, goal: np.ndarray,
                 rng: np.random.Generator, *, clearance: float = RELABEL_CLEARANCE,
                 tries: int = 100) -> np.ndarray | None:
    """A new goal in another free cell, more than ``clearance`` from every position; None when
    ``tries`` draws find none."""
    cells = [c for c in planner.free_cells if c != planner.cell_of(goal)]
    for _ in range(tries):
        cell = cells[int(rng.integers(len(cells)))]
        new: np.ndarray = (planner.center(cell)
                           + rng.uniform(-0.25, 0.25, 2) * planner.maze.maze_size_scaling)
        if np.linalg.norm(positions - new, axis=1).min() > clearance:
            return new
    return None


def relabel(dataset: TrajectoryDataset, task: str, *, fraction: float = RELABEL_FRACTION,
            seed: int = 0) -> TrajectoryDataset:
    """``dataset`` with the goals of ``fraction`` of its trajectories relabelled (module doc)."""
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    episodes = _episodes(dataset)
    rng = np.random.default_rng([int(seed), 3])
    env = gym.make(env_id(task), **ENV_KWARGS)
    try:
        planner = MazePlanner(cast(Any, env.unwrapped).maze)  # a PointMazeEnv (untyped)
    finally:
        env.close()
    target = max(1, round(fraction * len(episodes)))
    if target >= len(episodes):
        raise DatasetError(f"relabelling {fraction:g} of {len(episodes)} trajectories leaves no "
                           f"successful one; collect more goals")
    done = 0
    for i in rng.permutation(len(episodes)):
        ep = episodes[i]
        new = relabel_goal(planner, ep.observations[:, :2], ep.observations[0, 4:6], rng)
        if new is None:
            continue  # the trajectory covers the whole maze: keep it as it is
        observations = ep.observations.copy()
        observations[:, 4:6] = new
        episodes[i] = Episode(observations, ep.actions, np.zeros_like(ep.rewards), False)
        done += 1
        if done == target:
            break
    return TrajectoryDataset.from_episodes(
        episodes, dataset.action_low.numpy(), dataset.action_high.numpy(),
        f"{dataset.dataset_id}+relabel{round(100 * fraction)}pct-s{seed}")


def load_relabelled(task: str, episodes: int = DEFAULT_GOALS, seed: int = 0, noise: float = NOISE,
                    *, fraction: float = RELABEL_FRACTION, relabel_seed: int = 0) -> TrajectoryDataset:
    """The generated dataset with relabelled failures (D-), for the CPL baseline."""
    return relabel(load(task, episodes, seed, noise), task, fraction=fraction, seed=relabel_seed)

