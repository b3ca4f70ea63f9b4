"""Benchmark registry: each suite's tasks, data, evaluation env, headline score and the paper's
hyperparameters, as data.

Profiles: ``paper`` is the paper's table for the suite (Table 11 for MetaWorld); ``quick`` is a
CPU-sized variant for laptops and CI, named as such because it differs from the paper (smaller
network, fewer steps and evaluation episodes).

Observations: every suite observes states. MetaWorld also has the paper's image setting
(Table 4): ``--set obs=image`` selects its ``image`` variant, a suite of the same name whose
dataset, evaluation env and profiles are the image ones (paper: Table 11 with the ResNet-50
encoder; quick: the small conv encoder).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from preforl.config import TrainConfig
from preforl.data import adroit, antmaze, d4rl, maze2d, metaworld, minari_store, mujoco
from preforl.data.trajectories import TrajectoryDataset
from preforl.errors import SuiteError
from preforl.evaluate import EpisodeRecord

PROFILES = ("paper", "quick")


@dataclass(frozen=True)
class Suite:
    name: str
    tasks: tuple[str, ...]
    headline: str  # what eval/score means for this suite
    profiles: Mapping[str, Mapping[str, Any]]  # profile name -> hyperparameters
    load_dataset: Callable[[str], TrajectoryDataset]
    env_factory: Callable[[str], Callable[[], gym.Env]]  # task -> picklable env constructor
    eval_seeds: Callable[[str, int, int], list[int]]  # (task, run seed, n) -> episode seeds
    score: Callable[[str, Sequence[EpisodeRecord]], dict[str, float]]  # (task, episodes)
    stop_on_success: bool = False  # episodes may end at first success without changing score
    # Environments an evaluation job steps in lockstep, one batched policy call per step for
    # all: more make each episode's share of the policy cheaper, but take longer to build for
    # a process's first evaluation (benchmarks/evaluate.py; the measured choices are in the
    # README).
    eval_envs: int = 10
    collect: Callable[..., str] | None = None  # generates the dataset (generated suites only)
    # algo=cpl's dataset where it differs from load_dataset's (maze2d: relabelled failures, D-)
    cpl_dataset: Callable[[str], TrajectoryDataset] | None = None
    image: Suite | None = None  # the same suite on rendered images (obs=image), if it has one
    # the published Minari datasets a task reads (suites without ``collect``)
    published_ids: Callable[[str], Sequence[str]] | None = None

    def for_obs(self, obs: str) -> Suite:
        """This suite for ``obs`` (``state`` | ``image``)."""
        if obs != "image":
            return self
        if self.image is None:
            with_images = ", ".join(name for name, suite in SUITES.items() if suite.image)
            raise SuiteError(f"suite {self.name} has state observations only; obs=image is "
                             f"available for: {with_images}")
        return self.image

    def missing_datasets(self, task: str) -> list[str]:
        """The published datasets ``task`` reads that are not on disk (generated ones are made
        when a run needs them)."""
        if self.published_ids is None:
            return []
        return [did for did in self.published_ids(task) if not minari_store.dataset_exists(did)]

    def check_task(self, task: str) -> None:
        if task not in self.tasks:
            raise SuiteError(
                f"unknown task {task!r} for suite {self.name}; valid tasks: {', '.join(self.tasks)}"
            )

    def config(self, profile: str, **values: Any) -> TrainConfig:
        """The profile's hyperparameters with ``values`` (typed or strings) on top; with
        ``obs=image`` the image variant's profile."""
        suite = self.for_obs(str(values.get("obs", "state")).strip())
        if profile not in suite.profiles:
            raise SuiteError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
        return TrainConfig.from_values({**suite.profiles[profile], **values})


def success_score(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Headline = success % (success at any step of the episode)."""
    success = np.mean([r.success for r in records]) if records else float("nan")
    returns = np.mean([r.episode_return for r in records]) if records else float("nan")
    return {"score": 100.0 * success, "success_rate": float(success),
            "return_mean": float(returns), "episodes": float(len(records))}


def goals_score(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Headline = mean goals reached per episode: the return under ``maze2d.GoalCounting``,
    which pays 1 per goal contact (continuing task, goal resampled on contact)."""
    goals = np.array([r.episode_return for r in records], dtype=np.float64)
    mean = float(goals.mean()) if records else float("nan")
    return {"score": mean, "goals_mean": mean,
            "goals_std": float(goals.std()) if records else float("nan"),
            "success_rate": float(np.mean([r.success for r in records])) if records
            else float("nan"),
            "return_mean": mean, "episodes": float(len(records))}


_METAWORLD_PAPER = {  # Table 11 on state observations (the paper's images: _METAWORLD_IMAGE_PAPER)
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 100, "window": 200, "batch_size": 64,
    "steps": 15000, "lr": 3e-4, "operators": "action", "sigma": 0.01,
    "hidden": (1024, 1024, 1024), "eval_episodes": 50, "eval_every": 5000,
}
_METAWORLD_QUICK = {  # CPU-sized: the paper's loss settings on a smaller net and budget
    **_METAWORLD_PAPER,
    "hidden": (256, 256, 256), "steps": 3000, "eval_episodes": 20, "eval_every": 1000,
    "precision": "bf16",
}
# Table 11 as in the paper: 84x84 RGB, pre-trained ResNet-50 fine-tuned (appendix H.2), the
# MLP (1024, 1024, 1024) on its 2048 features; eval_every as for states (not in the table).
_METAWORLD_IMAGE_PAPER = {**_METAWORLD_PAPER, "obs": "image", "encoder": "resnet50"}
# CPU-sized, not the paper: the small conv encoder, a smaller batch and budget, and 10
# evaluation episodes (rendering runs at ~10 frames/s on a CPU: up to 500 frames an episode).
_METAWORLD_IMAGE_QUICK = {
    **_METAWORLD_QUICK, "obs": "image", "encoder": "conv", "batch_size": 16, "steps": 2000,
    "eval_episodes": 10, "eval_every": 1000,
}
_MAZE2D_PAPER = {  # Table 12
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 100, "window": 200, "batch_size": 64,
    "steps": 500, "lr": 3e-4, "operators": "action", "sigma": 0.01,
    "hidden": (1024, 1024, 1024), "eval_episodes": 50, "eval_every": 0,
}
_MAZE2D_QUICK = {  # CPU-sized: Table 12's loss settings and budget on a smaller net
    **_MAZE2D_PAPER,
    "hidden": (256, 256, 256), "eval_episodes": 20,
}

# eval_every (not in the tables): 5000, as for MetaWorld, i.e. 3 points per 15000-step run.
_ADROIT_PAPER = {  # Table 10 (eval: 20 episodes per point, Table 1)
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 64, "window": 200, "batch_size": 20,
    "steps": 15000, "lr": 3e-4, "operators": "action+state", "sigma": 0.01, "nprobe": 10,
    "n_neighbors": 10, "margin": 0.1, "hidden": (1024, 1024, 1024), "eval_episodes": 20,
    "eval_every": 5000,
}
_ADROIT_QUICK = {  # CPU-sized: Table 10's loss settings on a smaller net and budget
    **_ADROIT_PAPER,
    "hidden": (256, 256, 256), "steps": 3000, "eval_every": 1000, "precision": "bf16",
}
_SPARSE_MUJOCO_PAPER = {  # Table 14 (eval: 50 episodes per point, Table 2)
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 100, "window": 200, "batch_size": 64,
    "steps": 15000, "lr": 3e-4, "operators": "action", "sigma": 0.01,
    "hidden": (1024, 1024, 1024), "eval_episodes": 50, "eval_every": 5000,
}
_SPARSE_MUJOCO_QUICK = {  # CPU-sized: Table 14's loss settings on a smaller net and budget
    **_SPARSE_MUJOCO_PAPER,
    "hidden": (256, 256, 256), "steps": 3000, "eval_episodes": 20, "eval_every": 1000,
    "precision": "bf16",
}
# AntMaze: the paper gives no table. Our choice: the settings Tables 11 and 14 share (k 100,
# batch 64, 15000 steps; Maze2D's 500 steps, Table 12, look too few for an 8-joint ant); the
# action operator only, as for the other diverse, multi-start navigation data (Maze2D; the
# paper keeps the state operator for Adroit's narrow data, appendix H.1); 100 evaluation
# episodes, common for AntMaze in offline RL (a success %'s std error is then <= 5 points).
_ANTMAZE_PAPER = {**_SPARSE_MUJOCO_PAPER, "eval_episodes": 100}
_ANTMAZE_QUICK = {**_SPARSE_MUJOCO_QUICK}


_METAWORLD_STATE = Suite(
    name="metaworld",
    tasks=metaworld.TASKS,
    headline="success % (success at any step)",
    profiles={"paper": _METAWORLD_PAPER, "quick": _METAWORLD_QUICK},
    load_dataset=lambda task: metaworld.load(task),
    env_factory=lambda task: functools.partial(metaworld.make_env, task),
    eval_seeds=lambda task, seed, n: metaworld.eval_seeds(n, seed),
    score=lambda task, records: success_score(records),
    stop_on_success=True,
    collect=metaworld.collect,
)

SUITES: dict[str, Suite] = {
    "metaworld": dataclasses.replace(_METAWORLD_STATE, image=dataclasses.replace(
        _METAWORLD_STATE,
        profiles={"paper": _METAWORLD_IMAGE_PAPER, "quick": _METAWORLD_IMAGE_QUICK},
        load_dataset=lambda task: metaworld.load(task, obs="image"),
        env_factory=lambda task: functools.partial(metaworld.make_env, task, obs="image"),
        collect=functools.partial(metaworld.collect, obs="image"),
    )),
    "maze2d": Suite(
        name="maze2d",
        tasks=maze2d.TASKS,
        headline="mean goals reached per episode (continuing, goal resampled on contact, "
                 "fixed start)",
        profiles={"paper": _MAZE2D_PAPER, "quick": _MAZE2D_QUICK},
        load_dataset=lambda task: maze2d.load(task),
        env_factory=lambda task: functools.partial(maze2d.make_eval_env, task),
        eval_seeds=lambda task, seed, n: maze2d.eval_seeds(n, seed),
        score=lambda task, records: goals_score(records),
        eval_envs=25,
        collect=maze2d.collect,
        cpl_dataset=lambda task: maze2d.load_relabelled(task),
    ),
    "adroit": Suite(
        name="adroit",
        tasks=adroit.TASKS,
        headline="D4RL normalized score, 100*(mean return - ref_min)/(ref_max - ref_min)",
        profiles={"paper": _ADROIT_PAPER, "quick": _ADROIT_QUICK},
        load_dataset=lambda task: adroit.load(task),
        env_factory=lambda task: adroit.env_factory(task),
        eval_seeds=lambda task, seed, n: d4rl.eval_seeds(n, seed),
        score=adroit.score,
        published_ids=lambda task: [adroit.dataset_id(task)],
    ),
    "sparse-mujoco": Suite(
        name="sparse-mujoco",
        tasks=mujoco.TASKS,
        headline="success % (episode return above the dataset's 75th-percentile return)",
        profiles={"paper": _SPARSE_MUJOCO_PAPER, "quick": _SPARSE_MUJOCO_QUICK},
        load_dataset=lambda task: mujoco.load(task),
        env_factory=lambda task: mujoco.env_factory(task),
        eval_seeds=lambda task, seed, n: d4rl.eval_seeds(n, seed),
        score=mujoco.score,
        eval_envs=50,
        published_ids=mujoco.published_ids,
    ),
    "antmaze": Suite(
        name="antmaze",
        tasks=antmaze.TASKS,
        headline="success % (goal reached at any step)",
        profiles={"paper": _ANTMAZE_PAPER, "quick": _ANTMAZE_QUICK},
        load_dataset=lambda task: antmaze.load(task),
        env_factory=lambda task: antmaze.env_factory(task),
        eval_seeds=lambda task, seed, n: d4rl.eval_seeds(n, seed),
        score=lambda task, records: success_score(records),
        stop_on_success=True,
        eval_envs=50,
        published_ids=lambda task: [antmaze.dataset_id(task)],
    ),
}


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise SuiteError(f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}")
    return SUITES[name]
