"""CPL baseline (Hejna et al., 2023; paper eq. 3): the same contrastive loss as PREFORL, but the
negatives are segments of failed trajectories (D-), with their own states and steps."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from preforl.algorithms.base import Algorithm, StepTerms, contrastive_loss
from preforl.negatives import FailedSegments

if TYPE_CHECKING:
    from preforl.config import TrainConfig
    from preforl.data.trajectories import TrajectoryDataset
    from preforl.pairs import Segments

__all__ = ["Cpl"]


class Cpl(Algorithm):
    name = "cpl"
    needs_failures = True

    def negatives(self, dataset: TrajectoryDataset, config: TrainConfig, segments: Segments, *,
                  setup_seed: int) -> FailedSegments:
        return FailedSegments(dataset, segments)

    def loss(self, terms: StepTerms, config: TrainConfig) -> torch.Tensor:
        return contrastive_loss(terms, config)
