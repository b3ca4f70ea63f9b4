"""Random trajectories of a given size, for timing the trainer (benchmarks, wall-time
estimates), never for learning anything: states drift as random walks, actions are uniform."""

from __future__ import annotations

import numpy as np

from preforl.data.rendering import IMAGE_SIZE
from preforl.data.trajectories import Episode, TrajectoryDataset

__all__ = ["synthetic_dataset"]


def synthetic_dataset(obs_dim: int, act_dim: int, trajectories: int, failures: int,
                      length: int = 200, images: bool = False) -> TrajectoryDataset:
    """``trajectories`` successful and ``failures`` failed trajectories of ``length`` steps,
    actions in [-1, 1]; with ``images`` each step also has a random 84x84 RGB frame."""
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(trajectories + failures):
        obs = np.cumsum(rng.normal(0, 0.1, (length, obs_dim)), axis=0)
        actions = rng.uniform(-1, 1, (length, act_dim))
        frames = (rng.integers(0, 256, (length, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
                  if images else None)
        episodes.append(Episode(obs, actions, rng.random(length), success=i < trajectories,
                                images=frames))
    return TrajectoryDataset.from_episodes(episodes, -np.ones(act_dim), np.ones(act_dim),
                                           "synthetic")
