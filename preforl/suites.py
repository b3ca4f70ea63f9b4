"""Benchmark registry: each suite's tasks, data, evaluation env, headline score and the paper's
hyperparameters, as data.

Profiles: ``paper`` is the paper's table for the suite (Table 11 for MetaWorld, with state
observations); ``quick`` is a CPU-sized variant for laptops and CI, named as such because it
differs from the paper (smaller network, fewer steps and evaluation episodes).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from preforl.config import TrainConfig
from preforl.data import metaworld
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
    score: Callable[[Sequence[EpisodeRecord]], dict[str, float]]
    stop_on_success: bool = False  # episodes may end at first success without changing score
    collect: Callable[..., str] | None = None  # generates the dataset (generated suites only)

    def check_task(self, task: str) -> None:
        if task not in self.tasks:
            raise SuiteError(
                f"unknown task {task!r} for suite {self.name}; valid tasks: {', '.join(self.tasks)}"
            )

    def config(self, profile: str, **values: Any) -> TrainConfig:
        """The profile's hyperparameters with ``values`` (typed or strings) on top."""
        if profile not in self.profiles:
            raise SuiteError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
        return TrainConfig.from_values({**self.profiles[profile], **values})


def success_score(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Headline = success % (success at any step of the episode)."""
    success = np.mean([r.success for r in records]) if records else float("nan")
    returns = np.mean([r.episode_return for r in records]) if records else float("nan")
    return {"score": 100.0 * success, "success_rate": float(success),
            "return_mean": float(returns), "episodes": float(len(records))}


_METAWORLD_PAPER = {  # Table 11 (state observations instead of images)
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 100, "window": 200, "batch_size": 64,
    "steps": 15000, "lr": 3e-4, "operators": "action", "sigma": 0.01,
    "hidden": (1024, 1024, 1024), "eval_episodes": 50, "eval_every": 5000,
}
_METAWORLD_QUICK = {  # CPU-sized: the paper's loss settings on a smaller net and budget
    **_METAWORLD_PAPER,
    "hidden": (256, 256, 256), "steps": 3000, "eval_episodes": 20, "eval_every": 1000,
    "precision": "bf16",
}

SUITES: dict[str, Suite] = {
    "metaworld": Suite(
        name="metaworld",
        tasks=metaworld.TASKS,
        headline="success % (success at any step)",
        profiles={"paper": _METAWORLD_PAPER, "quick": _METAWORLD_QUICK},
        load_dataset=lambda task: metaworld.load(task),
        env_factory=lambda task: functools.partial(metaworld.make_env, task),
        eval_seeds=lambda task, seed, n: metaworld.eval_seeds(n, seed),
        score=success_score,
        stop_on_success=True,
        collect=metaworld.collect,
    ),
}


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise SuiteError(f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}")
    return SUITES[name]
