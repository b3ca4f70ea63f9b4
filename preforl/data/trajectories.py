"""Trajectory dataset as flat tensors, with the D+/D- split of paper section 2.

All steps of all trajectories are stored end to end in one tensor per field, so that segment
sampling (``preforl.segments``) gathers a whole batch with one index operation. Trajectory ``i``
owns rows ``starts[i] : starts[i] + lengths[i]``. Image datasets also hold ``images``, one
uint8 (H, W, 3) frame per row, beside the state vectors in ``observations``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from preforl.errors import DatasetError

__all__ = ["DatasetError", "Episode", "TrajectoryDataset"]


@dataclass(frozen=True)
class Episode:
    """One trajectory as arrays: T observations (the state each action was taken in), T actions,
    T rewards, and whether the episode reached the task's goal."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    success: bool
    images: np.ndarray | None = None  # (T, H, W, 3) uint8 frames of the same states, if any


@dataclass(frozen=True)
class TrajectoryDataset:
    observations: torch.Tensor  # (N, obs_dim) float32, all steps of all trajectories
    actions: torch.Tensor  # (N, act_dim) float32
    rewards: torch.Tensor  # (N,) float32, per-step reward (the state degrader's default score)
    starts: torch.Tensor  # (n_traj,) int64, first row of each trajectory
    lengths: torch.Tensor  # (n_traj,) int64
    success: torch.Tensor  # (n_traj,) bool, True = in D+
    action_low: torch.Tensor  # (act_dim,) float32, the environment's action bounds
    action_high: torch.Tensor  # (act_dim,)
    dataset_id: str
    images: torch.Tensor | None = None  # (N, H, W, 3) uint8, image datasets only
    # which rule made D+, as runs record it and the report names it ("": the suite's one,
    # documented with it); datasets of any rule set it (preforl.data.minari_any)
    success_rule: str = ""

    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[Episode],
        action_low: np.ndarray,
        action_high: np.ndarray,
        dataset_id: str,
    ) -> TrajectoryDataset:
        """Concatenates episodes and checks them; raises ``DatasetError`` on unusable data."""
        if not episodes:
            raise DatasetError(f"dataset {dataset_id!r} holds no episodes; regenerate or re-download it")
        lengths = np.array([len(ep.actions) for ep in episodes], dtype=np.int64)
        if (lengths == 0).any():
            episodes = [ep for ep, n in zip(episodes, lengths, strict=True) if n > 0]
            lengths = lengths[lengths > 0]
        observations = np.concatenate([ep.observations for ep in episodes]).astype(np.float32)
        actions = np.concatenate([ep.actions for ep in episodes]).astype(np.float32)
        rewards = np.concatenate([ep.rewards for ep in episodes]).astype(np.float32)
        for name, values in (("observations", observations), ("actions", actions),
                             ("rewards", rewards)):
            bad = ~np.isfinite(values)
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise DatasetError(
                    f"dataset {dataset_id!r} has {int(bad.sum())} NaN/inf values in {name} "
                    f"(first at step {row}); clean the data or regenerate the dataset"
                )
        images = None
        if any(ep.images is not None for ep in episodes):
            if any(ep.images is None or len(ep.images) != len(ep.actions) for ep in episodes):
                raise DatasetError(f"dataset {dataset_id!r} has frames for some steps only; "
                                   f"regenerate it")
            images = torch.from_numpy(np.concatenate([ep.images for ep in episodes])
                                      .astype(np.uint8, copy=False))
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        success = np.array([ep.success for ep in episodes], dtype=bool)
        if not success.any():
            raise DatasetError(
                f"dataset {dataset_id!r} has no successful trajectory, so D+ is empty and there "
                f"is nothing to prefer; use a dataset with successful episodes or lower the "
                f"success threshold"
            )
        return cls(
            observations=torch.from_numpy(observations),
            actions=torch.from_numpy(actions),
            rewards=torch.from_numpy(rewards),
            starts=torch.from_numpy(starts),
            lengths=torch.from_numpy(lengths),
            success=torch.from_numpy(success),
            action_low=torch.as_tensor(action_low, dtype=torch.float32),
            action_high=torch.as_tensor(action_high, dtype=torch.float32),
            dataset_id=dataset_id,
            images=images,
        )

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def positive(self) -> torch.Tensor:
        """Indices of the D+ trajectories."""
        return torch.nonzero(self.success).squeeze(1)

    @property
    def negative(self) -> torch.Tensor:
        """Indices of the D- trajectories."""
        return torch.nonzero(~self.success).squeeze(1)

    def rows(self, trajectories: torch.Tensor) -> torch.Tensor:
        """All step rows of the given trajectories, in order."""
        return torch.cat([torch.arange(int(s), int(s + n)) for s, n in
                          zip(self.starts[trajectories], self.lengths[trajectories], strict=True)])
