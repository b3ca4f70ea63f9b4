"""BC baseline: maximum likelihood on D+ (MSE under ``policy=fixed_var``, NLL under
``gaussian``).

BC's loss contrasts nothing. It still draws one ↓a copy per segment (fresh noise, never in the
loss or its gradient) so that its ``train/accuracy`` and the other pair metrics mean what they
mean for PREFORL: how often the policy prefers the demonstration to a noised copy of it."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from preforl.algorithms.base import Algorithm, StepTerms
from preforl.negatives import DegradedCopies

if TYPE_CHECKING:
    from preforl.config import TrainConfig
    from preforl.data.trajectories import TrajectoryDataset
    from preforl.pairs import Segments

__all__ = ["Bc"]


class Bc(Algorithm):
    name = "bc"

    def negatives(self, dataset: TrajectoryDataset, config: TrainConfig, segments: Segments, *,
                  setup_seed: int) -> DegradedCopies:
        return DegradedCopies(dataset, config, segments, operators=("action",), ratio=math.inf,
                              setup_seed=setup_seed)

    def loss(self, terms: StepTerms, config: TrainConfig) -> torch.Tensor:
        return terms.bc_loss
