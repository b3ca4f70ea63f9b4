"""Adroit (paper section 4, Table 1; appendix H.1, Table 10): pen, door, hammer and relocate with
the human, cloned and expert datasets of D4RL, read from Minari (``D4RL/<env>/<kind>-v2``).

Data. Minari's D4RL Adroit datasets were made by replaying D4RL's actions in gymnasium-robotics'
``AdroitHand*-v1`` with the env's infos recorded, so each step carries ``infos["success"]``, the
env's goal test (door: hinge opened past 1.35 rad; pen: orientation within the target's cone;
hammer: nail driven in; relocate: ball at the target). D+ rule: ``infos["success"]`` true at any
step of the trajectory. A dataset without that info falls back to a return above the middle of
its reference scores (normalized score > 50). Expert datasets are (nearly) all D+, so the state
operator's pool is then the whole dataset (``preforl.pairs``); human and cloned ones have a D-.

Evaluation runs on the dataset's own environment (``d4rl.env_constructor``: its evaluation spec,
else the spec it was recorded with, including its time limit), 20 episodes per point as in the
paper. Headline score: D4RL's normalized score, 100 * (mean return - min) / (max - min), with the
dataset's ``ref_min_score`` / ``ref_max_score`` when it has them, else D4RL's published
constants (measured on the old D4RL envs, so approximate on gymnasium-robotics). The env's
``info["success"]`` at any step gives the success rate, reported beside the score.

gymnasium-robotics 1.2.1-1.4.2 print a notice on import (``preforl/data/robotics.py`` keeps it
out of stderr): door's, hammer's and relocate's dense rewards changed in 1.2.1 without a new
env version. The change is the sign of the hand-to-object
term (``+0.1 * distance`` a step where D4RL's envs had ``-0.1``; Gymnasium-Robotics PR 220), so
returns here are higher than D4RL's envs would give by 0.2 * the summed distance: under half a
normalized point even when the hand never reaches the object (docs/benchmarks.md, "Adroit's
reward notice"; tests/test_suite_adroit.py checks the relation step by step).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym

from preforl.catalog import ADROIT_TASKS as TASKS
from preforl.data import d4rl
from preforl.data.minari_store import SuccessRule, load_trajectories, success_from_infos_or_return
from preforl.data.trajectories import DatasetError, TrajectoryDataset
from preforl.evaluate import EpisodeRecord
from preforl.scoring import episode_summary

__all__ = ["D4RL_REF_SCORES", "ENV_IDS", "TASKS", "dataset_id", "env_factory", "load",
           "reference_scores", "score", "split", "success_rule"]

ENV_IDS = {"pen": "AdroitHandPen-v1", "door": "AdroitHandDoor-v1",
           "hammer": "AdroitHandHammer-v1", "relocate": "AdroitHandRelocate-v1"}
D4RL_REF_SCORES = {  # D4RL infos.py (min = random policy, max = expert), docs/architecture.md, "Scores"
    "pen": (96.262799, 3076.8331017826877),
    "door": (-56.512833, 2880.5693087298737),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
}


def split(task: str) -> tuple[str, str]:
    """``door-human`` -> (``door``, ``human``); unknown tasks raise ``DatasetError``."""
    if task not in TASKS:
        raise DatasetError(f"unknown Adroit task {task!r}; valid tasks: {', '.join(TASKS)}")
    env, kind = task.split("-")
    return env, kind


def dataset_id(task: str) -> str:
    env, kind = split(task)
    return f"D4RL/{env}/{kind}-v2"


def reference_scores(task: str) -> tuple[float, float]:
    """(min, max) of the normalized score for ``task`` (see the module docstring)."""
    return d4rl.reference_scores(dataset_id(task), D4RL_REF_SCORES[split(task)[0]])


def success_rule(task: str) -> SuccessRule:
    """The D+ rule of the module docstring for one Minari episode."""
    low, high = reference_scores(task)
    return success_from_infos_or_return((low + high) / 2)


def load(task: str) -> TrajectoryDataset:
    """The task's dataset; missing -> ``DatasetError`` naming ``minari download <id>``."""
    did = dataset_id(task)
    d4rl.dataset_metadata(did)  # a missing dataset fails here, with the download command
    return load_trajectories(did, success_rule(task))


def env_factory(task: str) -> Callable[[], gym.Env]:
    """Picklable constructor of the task's evaluation environment."""
    return d4rl.env_constructor(dataset_id(task), ENV_IDS[split(task)[0]])


def score(task: str, records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Headline = D4RL normalized score of the mean return (see the module docstring)."""
    summary = episode_summary(records)
    if not records:
        return {"score": float("nan"), **summary}
    low, high = reference_scores(task)
    returns = [r.episode_return for r in records]
    return {"score": d4rl.normalized_score(returns, low, high), **summary}
