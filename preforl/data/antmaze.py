"""AntMaze (paper appendix G, Table 9): umaze-diverse, large-play and large-diverse from Minari
(``D4RL/antmaze/<task>-v2``, recorded on gymnasium-robotics' ``AntMaze_*-v4``).

Data. Minari's AntMaze episodes are continuing-task rollouts of a waypoint-following ant
towards one goal per episode (the goal is not resampled on contact), cut at the env's time
limit, with ``infos["success"]`` (ant within 0.45 of the goal) at every step. D+ rule:
``infos["success"]`` at any step; a dataset without that info falls back to a sparse return
above 0 (the sparse reward is 1 at the goal). Observations are ``observation`` (27) then
``desired_goal`` (2), flattened (``minari_store.flatten_observations``) in data and
evaluation alike.

Evaluation runs on the dataset's evaluation environment (Minari stores one with the fixed
start ``r`` and goal ``g`` cells of D4RL's evaluation maps; ``d4rl.env_constructor``), wrapped to
return the flat observation. Headline score: success % (goal reached at any step, as D4RL's
evaluation envs end the episode there); episodes stop at the first success, which leaves the
score unchanged. The time limit is the env's (700 steps for umaze, 1000 for large).
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym

from preforl.catalog import ANTMAZE_TASKS as TASKS
from preforl.data import d4rl
from preforl.data.minari_store import load_trajectories, success_from_infos_or_return
from preforl.data.trajectories import DatasetError, TrajectoryDataset

__all__ = ["ENV_IDS", "TASKS", "dataset_id", "env_factory", "load", "success_rule"]

ENV_IDS = {"umaze-diverse": "AntMaze_UMaze-v4", "large-play": "AntMaze_Large-v4",
           "large-diverse": "AntMaze_Large_Diverse_GR-v4"}  # Minari's generation envs


def dataset_id(task: str) -> str:
    if task not in TASKS:
        raise DatasetError(f"unknown AntMaze task {task!r}; valid tasks: {', '.join(TASKS)}")
    return f"D4RL/antmaze/{task}-v2"


success_rule = success_from_infos_or_return(0.0)  # the D+ rule of the module docstring


def load(task: str) -> TrajectoryDataset:
    """The task's dataset; missing -> ``DatasetError`` naming ``minari download <id>``."""
    did = dataset_id(task)
    d4rl.dataset_metadata(did)  # a missing dataset fails here, with the download command
    return load_trajectories(did, success_rule)


def env_factory(task: str) -> Callable[[], gym.Env]:
    """Picklable constructor of the task's evaluation environment (flat observations)."""
    return d4rl.env_constructor(dataset_id(task), ENV_IDS[task])
