"""Contrastive pairs for one gradient step (Algorithm 1's inner loop, paper section 3).

Each step samples M preferred segments ς⁺ ~ Σ(D+, k) and asks the algorithm's
``NegativeSource`` (``preforl.negatives``) for their negatives: degraded copies of them
(PREFORL, and BC's diagnostic copies) or segments of failed trajectories (CPL).

With ``obs=image`` the batch's states are the dataset's uint8 frames; the state degrader still
searches neighbours on the low-dimensional state vectors the dataset keeps beside them (the
paper allows feature-space distances for images; Table 11 uses ↓a only).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import torch

from preforl.config import TrainConfig
from preforl.data.trajectories import TrajectoryDataset
from preforl.errors import DatasetError
from preforl.segments import sample_segments

if TYPE_CHECKING:
    from preforl.algorithms import Algorithm

__all__ = ["PairBatch", "PairSampler", "Segments"]


@dataclass(frozen=True)
class PairBatch:
    states: torch.Tensor  # (B, k, obs_dim) preferred segments' states, or (B, k, H, W, 3) frames
    actions: torch.Tensor  # (B, k, act_dim)
    mask: torch.Tensor  # (B, k) True = real step
    neg_actions: torch.Tensor  # (B, M, k, act_dim)
    # The negatives' own states and steps, where they are segments of other trajectories (CPL:
    # (B, k, ...) and (B, k)); None where they are degraded copies, which share the positive's.
    neg_states: torch.Tensor | None = None
    neg_mask: torch.Tensor | None = None

    @property
    def policy_inputs(self) -> torch.Tensor:
        """What the policy's one forward pass sees: the positive states, then the negatives'
        own states where they have them."""
        if self.neg_states is None:
            return self.states
        return torch.cat([self.states, self.neg_states])


class Segments:
    """The dataset's steps on ``device``, and batches of segments Σ(τ, k) drawn from a set of
    its trajectories."""

    def __init__(self, dataset: TrajectoryDataset, config: TrainConfig, device: torch.device
                 ) -> None:
        self.config = config
        self.device = device
        self.starts, self.lengths = dataset.starts, dataset.lengths
        # PairSampler has checked that an obs=image dataset holds images
        self.observations = (cast(torch.Tensor, dataset.images) if config.obs == "image" else
                             dataset.observations).to(device)
        self.actions = dataset.actions.to(device)

    def sample(self, trajectories: torch.Tensor, generator: torch.Generator
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """``batch_size`` segments of trajectories drawn from ``trajectories`` (indices): rows
        (B, k) into the step tensors and mask (B, k), on ``device``; ``generator`` is a CPU one."""
        pick = torch.randint(len(trajectories), (self.config.batch_size,), generator=generator)
        chosen = trajectories[pick]
        rows, mask = sample_segments(self.starts[chosen], self.lengths[chosen], k=self.config.k,
                                     window=self.config.window, generator=generator)
        return rows.to(self.device), mask.to(self.device)


class PairSampler:
    """Samples ``PairBatch``es: preferred segments of D+, and the algorithm's negatives for
    them (built once here, from ``setup_seed``, so a resumed run rebuilds them exactly)."""

    def __init__(
        self, dataset: TrajectoryDataset, config: TrainConfig, algorithm: Algorithm, *,
        device: torch.device, setup_seed: int,
    ) -> None:
        if config.obs == "image" and dataset.images is None:
            raise DatasetError(
                f"obs=image needs a dataset of rendered frames, but {dataset.dataset_id!r} holds "
                f"state vectors only; collect the image dataset (e.g. python -m preforl collect "
                f"--suite metaworld --task TASK --obs image) or use obs=state"
            )
        self.device = device
        self.positive = dataset.positive
        self.segments = Segments(dataset, config, device)
        self.negatives = algorithm.negatives(dataset, config, self.segments,
                                             setup_seed=setup_seed)

    def sample(self, generator: torch.Generator, noise: torch.Generator) -> PairBatch:
        """One batch; ``generator`` (CPU) draws indices, ``noise`` (on ``device``) draws noise."""
        rows, mask = self.segments.sample(self.positive, generator)
        states, actions = self.segments.observations[rows], self.segments.actions[rows]
        negatives = self.negatives.sample(rows, actions, generator, noise)
        return PairBatch(states, actions, mask, negatives.actions, negatives.states,
                         negatives.mask)
