"""Tiny Minari datasets from real rollouts of a suite's own environment, for tests.

``rollout_dataset`` plays a few short episodes in ``gym.make(env_id, **env_kwargs)`` with a
seeded random policy (or the given one), records them in Minari's layout (T+1 observations,
per-step infos restricted to ``info_keys``) and writes them under the real dataset id with
``minari_store.write_dataset`` (the env spec is stored, so evaluation can rebuild the env).
Random policies never reach the Adroit or AntMaze goals in 30 steps, so ``success_episodes``
sets ``infos["success"]`` on the last step of the listed episodes: the labels are constructed,
the states, actions and rewards stay those of the real rollouts.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import gymnasium_robotics
import numpy as np

from preforl.data.minari_store import MinariEpisode, write_dataset

gym.register_envs(gymnasium_robotics)
Policy = Callable[[Any, np.random.Generator], np.ndarray]


def random_policy(space: gym.spaces.Box) -> Policy:
    return lambda obs, rng: rng.uniform(space.low, space.high).astype(np.float32)


def rollout(env: gym.Env, policy: Policy, seed: int, steps: int,
            info_keys: Sequence[str]) -> MinariEpisode:
    """One episode of at most ``steps`` steps, truncated there if it has not ended."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    infos: dict[str, list] = {key: [] for key in info_keys}
    for t in range(steps):
        action = policy(obs, rng)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        for key in info_keys:
            infos[key].append(info[key])
        terms.append(bool(terminated))
        truncs.append(bool(truncated) or (t == steps - 1 and not terminated))
        if terminated or truncated:
            break
    if isinstance(obs, Mapping):
        stacked: Any = {k: np.stack([o[k] for o in observations]) for k in obs}
    else:
        stacked = np.stack(observations)
    return MinariEpisode(stacked, np.stack(actions), np.asarray(rewards), np.asarray(terms),
                         np.asarray(truncs), {k: np.asarray(v) for k, v in infos.items()}, seed)


def rollout_dataset(
    dataset_id: str,
    env_id: str,
    *,
    episodes: int = 4,
    steps: int = 30,
    seeds: Sequence[int] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    policy: Policy | None = None,
    info_keys: Sequence[str] = ("success",),
    success_episodes: Sequence[int] = (),
    extra_metadata: Mapping[str, Any] | None = None,
) -> list[MinariEpisode]:
    """Writes ``episodes`` real rollouts as Minari dataset ``dataset_id``; returns them."""
    env = gym.make(env_id, **dict(env_kwargs or {}))
    policy = policy or random_policy(env.action_space)
    seeds = list(seeds) if seeds is not None else list(range(episodes))
    try:
        records = [rollout(env, policy, s, steps, info_keys) for s in seeds]
        for i in success_episodes:
            records[i].infos["success"][-1] = True
        write_dataset(dataset_id, records, env_id=env_id, env_kwargs=env_kwargs,
                      observation_space=env.observation_space, action_space=env.action_space,
                      description=f"test fixture: {len(records)} rollouts of {env_id}",
                      extra_metadata=extra_metadata)
    finally:
        env.close()
    return records
