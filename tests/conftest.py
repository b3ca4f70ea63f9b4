"""Shared fixtures: a synthetic toy dataset whose expert action is a known function of state."""

import numpy as np
import pytest

from preforl.data.trajectories import Episode, TrajectoryDataset

TOY_OBS, TOY_ACT = 6, 3


def toy_expert(obs: np.ndarray) -> np.ndarray:
    weights = np.linspace(-1, 1, TOY_OBS * TOY_ACT).reshape(TOY_OBS, TOY_ACT)
    return np.tanh(obs @ weights)


def make_toy_dataset(n_success=16, n_failure=8, length=60, seed=0, short_every=0):
    """Expert episodes (success) follow ``toy_expert``; failures act at random. Rewards are the
    negative distance of the action to the expert's, so failures score lower (state degrader).
    ``short_every`` makes every n-th success episode 10 steps long (masked segments)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_success + n_failure):
        success = i < n_success
        n = 10 if success and short_every and i % short_every == 0 else length
        obs = np.cumsum(rng.normal(0, 0.3, (n, TOY_OBS)), axis=0)
        expert = toy_expert(obs)
        actions = expert if success else rng.uniform(-1, 1, (n, TOY_ACT))
        rewards = -np.linalg.norm(actions - expert, axis=1)
        episodes.append(Episode(obs, actions, rewards, success))
    return TrajectoryDataset.from_episodes(episodes, -np.ones(TOY_ACT), np.ones(TOY_ACT), "toy")


@pytest.fixture
def toy_dataset():
    return make_toy_dataset()


def assert_matches_one_env_loop(make_env, obs_dim, act_dim, seeds, encoder=None, hidden=(16,),
                                **options):
    """Vectorised evaluation of a small random policy (on images with ``encoder``) against one
    env per episode; returns the vectorised records. Batched and single-row float32 matmuls
    round differently, so returns agree closely rather than exactly."""
    import torch

    from preforl.evaluate import EvalJob, PolicySnapshot, evaluate_policy, run_episodes
    from preforl.policy import MLPPolicy

    policy = MLPPolicy(obs_dim, act_dim, hidden, kind="fixed_var", encoder=encoder,
                       action_low=-torch.ones(act_dim), action_high=torch.ones(act_dim))
    stop = options.pop("stop_on_success", False)
    precision = options.pop("precision", "fp32")
    vectorised = evaluate_policy(policy, make_env, seeds, stop_on_success=stop,
                                 precision=precision, **options)
    snapshot = PolicySnapshot.of(policy)
    single = [run_episodes(EvalJob(make_env, snapshot, (s,), num_envs=1, stop_on_success=stop,
                                   precision=precision))[0] for s in seeds]
    assert [r.seed for r in vectorised] == list(seeds)
    tolerance = 1e-5 if precision == "fp32" else 1e-2  # bf16 rounds each layer's output
    for a, b in zip(vectorised, single, strict=True):
        assert (a.seed, a.length, a.success) == (b.seed, b.length, b.success)
        assert a.episode_return == pytest.approx(b.episode_return, rel=tolerance, abs=1e-9)
    return vectorised
