"""The minari suite: any Minari dataset on this machine, its id the task (``--suite minari
--task ID``), trained on as recorded and evaluated in the environment it records.

Data. The dataset must be under ``MINARI_DATASETS_PATH`` (else ``~/.minari/datasets``);
``minari download ID`` fetches a published one. Its observations and actions must be Box
spaces: the policy is an MLP on one state vector with continuous actions, so a Dict (goal)
observation space or a Discrete space is refused, naming it. Rewards stay as recorded (the
state operator's default score). The network's input and output sizes are the dataset's.

D+ (the successful trajectories), by the first rule that applies:

1. ``success_return`` set (``--set success_return=X``): the episode's return is strictly above X.
   Set, it is chosen over the dataset's infos, so that a dataset whose infos call every episode
   a success (or none) can still be split.
2. Every episode's infos carry ``success`` (else ``is_success``, gymnasium-robotics' name): it is
   true at any step.
3. Else the return is strictly above the dataset's 75th-percentile return (Sparse-MuJoCo's
   threshold, ``preforl.data.mujoco``).

The rule as text (``Split.rule``, e.g. ``infos["is_success"] at any step`` or ``return > -612.3
(the dataset's 75th-percentile return)``) is the dataset's ``success_rule``: ``train`` logs it with
its params and writes it in ``result.json``, a sweep tags each trial run with it, and the report
names it for each dataset. A rule under which no trajectory succeeds, or every one does, is
refused, naming the rule.

Evaluation. In the environment the dataset records for evaluation (its ``eval_env_spec``, else
its ``env_spec``: what ``MinariDataset.recover_environment(eval_env=True)`` makes), or in
``--set eval_env=ENV_ID`` (that registered env with its default arguments). Its spaces must be
the dataset's, and for an infos rule its step infos must carry the key. Episodes are played to
their end. One succeeds under the dataset's rule: the infos key true at any step, or its return
above the same threshold. Headline score: success %, with ``return_mean`` beside it and, for a
return rule, ``return_threshold``.

``check`` makes every check above (a sweep makes it before Ray starts); what it finds is cached
per version of the dataset (``d4rl.metadata_version``) and options, so a sweep's trials check a
dataset once.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import minari
import numpy as np

from preforl.data import d4rl
from preforl.data.minari_store import (
    SuccessRule,
    load_trajectories,
    missing_dataset_error,
    success_from_infos,
    success_from_return,
)
from preforl.data.mujoco import PERCENTILE
from preforl.data.trajectories import DatasetError, TrajectoryDataset
from preforl.evaluate import EpisodeRecord
from preforl.scoring import episode_summary, success_score

__all__ = ["SUCCESS_KEYS", "SuccessInfo", "Split", "check", "env_factory", "load", "make_env",
           "score", "split"]

SUCCESS_KEYS = ("success", "is_success")  # the infos keys of rule 2, the first found wins


@dataclass(frozen=True)
class Split:
    """A dataset's D+ rule and the split it makes."""

    rule: str  # as runs record it and the report names it
    info_key: str | None  # the infos key that decides success; None: the return does
    threshold: float | None  # the return D+ is strictly above (return rules)
    successes: int
    episodes: int

    def judge(self) -> SuccessRule:
        """The rule as ``minari_store.load_trajectories`` applies it to one episode."""
        if self.info_key is not None:
            return functools.partial(success_from_infos, key=self.info_key)
        assert self.threshold is not None  # a rule decides by the infos or by the return
        return success_from_return(self.threshold)


def split(dataset_id: str, success_return: float | None) -> Split:
    """The D+ rule of the module docstring for ``dataset_id`` and the split it makes; refuses
    a dataset that is missing, has spaces the policy cannot take, or an empty D+ or D-."""
    return _split(d4rl.metadata_version(dataset_id), dataset_id, success_return)


@functools.lru_cache(maxsize=64)
def _split(version: tuple[str, int], dataset_id: str, success_return: float | None) -> Split:
    dataset = _open(dataset_id)
    returns: list[float] = []
    infos: dict[str, list[bool]] = {key: [] for key in SUCCESS_KEYS}
    for episode in dataset.iterate_episodes():
        if not len(episode.rewards):  # loading drops it too (TrajectoryDataset.from_episodes)
            continue
        returns.append(float(np.sum(episode.rewards)))  # as success_from_return sums them
        for name in SUCCESS_KEYS:
            if name in (episode.infos or {}):
                infos[name].append(success_from_infos(episode, name))
    if not returns:
        raise DatasetError(f"dataset {dataset_id!r} holds no episode with a step; use another "
                           f"dataset")
    key = next((k for k in SUCCESS_KEYS if len(infos[k]) == len(returns)), None)
    if success_return is not None:
        found = Split(f"return > {success_return:g} (success_return)", None, success_return,
                      sum(r > success_return for r in returns), len(returns))
    elif key is not None:
        found = Split(f'infos["{key}"] at any step', key, None, sum(infos[key]), len(returns))
    else:
        threshold = float(np.percentile(returns, PERCENTILE))
        found = Split(f"return > {threshold:.6g} (the dataset's {PERCENTILE:g}th-percentile "
                      f"return)", None, threshold, sum(r > threshold for r in returns),
                      len(returns))
    if found.successes in (0, found.episodes):
        raise DatasetError(_one_sided(dataset_id, found, returns, success_return is not None))
    return found


def _one_sided(dataset_id: str, found: Split, returns: list[float], by_user: bool) -> str:
    """The message for a split with no D+ or no D- trajectory: the rule, and a return
    threshold that would split the dataset (if any does)."""
    empty, other = ("D+", "successful") if not found.successes else ("D-", "failed")
    low, high = min(returns), max(returns)
    if low == high:
        fix = (f"all its returns are {low:g}, so no return threshold splits it either; use "
               f"another dataset")
    else:
        fix = (f"pass {'another ' if by_user else ''}--set success_return=X with X from {low:g} "
               f"to below {high:g} (its returns' range) to split it by return")
    return (f"dataset {dataset_id!r} has no {other} trajectory under its D+ rule {found.rule} "
            f"({found.successes} of {found.episodes} episodes succeed), so {empty} is empty; {fix}")


def _open(dataset_id: str) -> minari.MinariDataset:
    """The local dataset, its spaces checked (the policy takes Box observations and actions)."""
    try:
        dataset = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        raise missing_dataset_error(dataset_id, None) from None
    for what, space in (("observation", dataset.observation_space),
                        ("action", dataset.action_space)):
        if not isinstance(space, gym.spaces.Box):
            raise DatasetError(
                f"dataset {dataset_id!r} has the {type(space).__name__} {what} space {space}; "
                f"the policy takes Box observations and actions only (one vector in, continuous "
                f"actions out): use a dataset with Box spaces")
    return dataset


def load(dataset_id: str, success_return: float | None) -> TrajectoryDataset:
    """The dataset with D+ by its rule, which it records as its ``success_rule``."""
    found = split(dataset_id, success_return)
    return replace(load_trajectories(dataset_id, found.judge()), success_rule=found.rule)


class SuccessInfo(gym.Wrapper):
    """Copies ``info[key]`` into ``info["success"]``, the key evaluation reads
    (``preforl.evaluate``), for datasets whose success info has another name."""

    def __init__(self, env: gym.Env, key: str) -> None:
        super().__init__(env)
        self.key = key

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "success": bool(info.get(self.key))}


def make_env(spec_json: str, success_key: str | None) -> gym.Env:
    """The evaluation env of ``spec_json``, reporting ``success_key`` as ``info["success"]``."""
    env = d4rl.make_env(spec_json)
    return env if success_key in (None, "success") else SuccessInfo(env, success_key)


def env_factory(dataset_id: str, success_return: float | None, eval_env: str
                ) -> functools.partial[gym.Env]:
    """A picklable zero-argument constructor of the evaluation env, checked (``check``)."""
    check(dataset_id, success_return, eval_env)
    key = split(dataset_id, success_return).info_key
    return functools.partial(make_env, _env_json(dataset_id, eval_env), key)


def check(dataset_id: str, success_return: float | None, eval_env: str) -> None:
    """Every check of the module docstring, each failure one message naming the fix."""
    found = split(dataset_id, success_return)
    _check_env(d4rl.metadata_version(dataset_id), dataset_id, eval_env, found)


def _env_json(dataset_id: str, eval_env: str) -> str:
    if eval_env:
        try:
            return gym.spec(eval_env).to_json()
        except (gym.error.Error, ValueError) as error:
            raise DatasetError(f"eval_env={eval_env!r} is not a registered gymnasium environment "
                               f"with a 'module:Class' entry point ({_first_line(error)}); pass "
                               f"another, or drop eval_env to evaluate in the dataset's "
                               f"own") from None
    spec = d4rl.stored_spec_json(dataset_id)
    if spec is None:
        raise DatasetError(f"dataset {dataset_id!r} records no environment to evaluate in (no "
                           f"env_spec in its metadata); pass --set eval_env=ENV_ID, a registered "
                           f"gymnasium id with the dataset's spaces")
    return spec


@functools.lru_cache(maxsize=64)
def _check_env(version: tuple[str, int], dataset_id: str, eval_env: str, found: Split) -> None:
    """The evaluation env can be made here, has the dataset's spaces and, for an infos rule,
    reports its key after a step."""
    where = f"eval_env {eval_env!r}" if eval_env else f"the environment dataset {dataset_id!r} records"
    fix = ("pass another eval_env, or drop it to evaluate in the dataset's own" if eval_env else
           "pass --set eval_env=ENV_ID, a registered gymnasium id with the dataset's spaces")
    try:
        env = d4rl.make_env(_env_json(dataset_id, eval_env))
    except DatasetError:
        raise
    except Exception as error:  # an entry point can fail any way: import, arguments, assets
        raise DatasetError(f"{where} cannot be made here ({type(error).__name__}: "
                           f"{_first_line(error)}); {fix}") from None
    dataset = _open(dataset_id)
    try:
        for what, made, recorded in (("observation", env.observation_space,
                                      dataset.observation_space),
                                     ("action", env.action_space, dataset.action_space)):
            if not isinstance(made, gym.spaces.Box) or made.shape != recorded.shape:
                raise DatasetError(f"{where} has the {what} space {made}, the dataset {recorded}; "
                                   f"{fix}")
        if found.info_key is not None:
            env.reset(seed=0)
            env.action_space.seed(0)
            info = env.step(env.action_space.sample())[-1]
            if found.info_key not in info:
                raise DatasetError(
                    f"{where} reports no info[{found.info_key!r}] after a step, which the "
                    f"dataset's D+ rule {found.rule} needs to judge episodes; pass --set "
                    f"success_return=X to judge them by return, or an eval_env that reports it")
    finally:
        env.close()


def _first_line(error: Exception) -> str:
    return (str(error).strip().splitlines() or ["no details"])[0]


def score(dataset_id: str, records: Sequence[EpisodeRecord], success_return: float | None
          ) -> dict[str, float]:
    """Headline = success % under the dataset's rule (see the module docstring)."""
    found = split(dataset_id, success_return)
    if found.threshold is None:  # the infos key at any step: the episodes' own success
        return success_score(records)
    returns = np.array([r.episode_return for r in records], dtype=np.float64)
    summary = episode_summary(records, success=returns > found.threshold)
    return {"score": 100.0 * summary["success_rate"], **summary,
            "return_threshold": found.threshold}
