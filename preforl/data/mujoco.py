"""Sparse-MuJoCo (paper section 4, Table 2; appendix H.4, Tables 13 and 14): halfcheetah,
walker2d and hopper with the medium and medium-expert datasets, rewards made sparse as in CDE.

Data. Minari's ``mujoco/<env>/medium-v0`` and ``expert-v0`` (generated on the ``-v5`` envs; the
paper used D4RL's ``-v2`` datasets, which Minari does not carry). medium-expert = medium + expert
combined with ``minari.combine_datasets`` and stored once, atomically, as
``mujoco/<env>/medium-expert-v0`` (its metadata names the sources; ``preforl_derived`` = true).

Sparse rewards. The return threshold of a dataset is the 75th percentile (``numpy.percentile``,
linear) of its episode returns. D+ = episodes with return strictly above it; D- = the rest.
The dense rewards are replaced by the sparse label: 1 on the last step of a D+ episode, 0 on
every other step, so an episode's sparse return is its label (the ↓s operator, if enabled,
scores with these). Episodes end at termination or at 1000 steps (the ``-v5`` time limit).

Evaluation plays full episodes (no early stop) on the dataset's environment; an episode
succeeds iff its dense return exceeds the same threshold. Headline score: success %. The score
dict also carries ``return_threshold`` (the dataset's 75th percentile, what is used) and
``return_threshold_table13`` (the paper's D4RL value, for reference only: returns on the v5
envs differ), so both are logged as ``eval/return_threshold*`` with every evaluation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from preforl.catalog import MUJOCO_TASKS as TASKS
from preforl.data import d4rl
from preforl.data.minari_store import (
    combine_datasets,
    dataset_exists,
    load_trajectories,
)
from preforl.data.trajectories import DatasetError, TrajectoryDataset
from preforl.evaluate import EpisodeRecord
from preforl.scoring import episode_summary

__all__ = ["ENV_IDS", "TABLE13_THRESHOLDS", "TASKS", "dataset_id", "download_hint",
           "ensure_dataset", "env_factory", "episode_returns", "load", "published_ids",
           "return_threshold", "score", "source_ids", "split"]

ENV_IDS = {"halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5", "hopper": "Hopper-v5"}
PERCENTILE = 75.0
TABLE13_THRESHOLDS = {  # D4RL -v2 datasets (paper appendix H.4, Table 13)
    "halfcheetah-medium": 4909.1, "walker2d-medium": 3697.8, "hopper-medium": 1621.5,
    "halfcheetah-medium-expert": 10703.4, "walker2d-medium-expert": 4924.8,
    "hopper-medium-expert": 3561.9,
}
_THRESHOLDS: dict[tuple[str, int], float] = {}  # (metadata path, mtime) -> threshold


def split(task: str) -> tuple[str, str]:
    """``hopper-medium-expert`` -> (``hopper``, ``medium-expert``)."""
    if task not in TASKS:
        raise DatasetError(f"unknown Sparse-MuJoCo task {task!r}; valid tasks: {', '.join(TASKS)}")
    env, kind = task.split("-", 1)
    return env, kind


def source_ids(task: str) -> list[str]:
    """The Minari datasets the task's data comes from."""
    env, kind = split(task)
    return [f"mujoco/{env}/{part}-v0" for part in kind.split("-")]


def dataset_id(task: str) -> str:
    env, kind = split(task)
    return f"mujoco/{env}/{kind}-v0"


def download_hint(task: str) -> str:
    """The command(s) that fetch the task's source datasets."""
    hint = " && ".join(f"minari download {source}" for source in source_ids(task))
    if len(source_ids(task)) > 1:
        hint += f" ({dataset_id(task)} is built from both on first use)"
    return hint


def published_ids(task: str) -> list[str]:
    """The Minari datasets the task reads: its combined dataset once built, else its sources."""
    did = dataset_id(task)
    return [did] if len(source_ids(task)) > 1 and dataset_exists(did) else source_ids(task)


def ensure_dataset(task: str) -> str:
    """The task's dataset id, combining medium and expert first where needed (cached)."""
    did, sources = dataset_id(task), source_ids(task)
    if len(sources) > 1 and not dataset_exists(did):
        combine_datasets(did, sources, missing_hint=download_hint(task),
                         extra_metadata={"preforl_derived": True, "preforl_task": task})
    return did


def episode_returns(data: TrajectoryDataset) -> np.ndarray:
    """Undiscounted return of every trajectory (float64 sums of the stored rewards)."""
    return np.add.reduceat(data.rewards.double().numpy(), data.starts.numpy())


def load(task: str) -> TrajectoryDataset:
    """The task's dataset with the sparse labels and rewards of the module docstring."""
    did = ensure_dataset(task)
    d4rl.dataset_metadata(did, download_hint(task))  # missing -> the download command(s)
    dense = load_trajectories(did, lambda episode: True)  # D+ is decided from the returns
    returns = episode_returns(dense)
    threshold = float(np.percentile(returns, PERCENTILE))
    success = returns > threshold
    if not success.any():
        raise DatasetError(
            f"dataset {did!r}: no episode has a return above its {PERCENTILE:g}th-percentile "
            f"threshold {threshold:.1f} (all {len(returns)} returns are equal), so D+ is empty; "
            f"use a dataset whose episodes differ in return")
    last = (dense.starts + dense.lengths - 1)[torch.from_numpy(success)]
    rewards = torch.zeros_like(dense.rewards)
    rewards[last] = 1.0
    _THRESHOLDS[d4rl.metadata_version(did)] = threshold
    return dataclasses.replace(dense, rewards=rewards, success=torch.from_numpy(success))


def return_threshold(task: str) -> float:
    """The task's 75th-percentile return threshold (loads the dataset if not yet known)."""
    did = ensure_dataset(task)
    d4rl.dataset_metadata(did, download_hint(task))
    if d4rl.metadata_version(did) not in _THRESHOLDS:
        load(task)
    return _THRESHOLDS[d4rl.metadata_version(did)]


def env_factory(task: str) -> Callable[[], gym.Env]:
    """Picklable constructor of the evaluation env (the medium dataset's; the same env)."""
    source = source_ids(task)[0]
    d4rl.dataset_metadata(source, download_hint(task))
    return d4rl.env_constructor(source, ENV_IDS[split(task)[0]])


def score(task: str, records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Headline = success % with success = episode return > the dataset's threshold."""
    threshold = return_threshold(task)
    returns = np.array([r.episode_return for r in records], dtype=np.float64)
    summary = episode_summary(records, success=returns > threshold)
    return {"score": 100.0 * summary["success_rate"], **summary, "return_threshold": threshold,
            "return_threshold_table13": TABLE13_THRESHOLDS[task]}
