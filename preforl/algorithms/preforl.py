"""PREFORL (Algorithm 1, loss eq. 6): each preferred segment ς⁺ ~ Σ(D+, k) is contrasted with
one degraded copy per enabled operator, ↓a (eq. 4: Gaussian action noise) and ↓s (eq. 5: the
action of a nearby state with a lower score); no value function, no D- segments."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from preforl.algorithms.base import Algorithm, StepTerms, contrastive_loss
from preforl.negatives import DegradedCopies

if TYPE_CHECKING:
    from preforl.config import TrainConfig
    from preforl.data.trajectories import TrajectoryDataset
    from preforl.pairs import Segments

__all__ = ["Preforl"]


class Preforl(Algorithm):
    name = "preforl"

    def negatives(self, dataset: TrajectoryDataset, config: TrainConfig, segments: Segments, *,
                  setup_seed: int) -> DegradedCopies:
        return DegradedCopies(dataset, config, segments, operators=config.operator_list,
                              ratio=config.ratio, setup_seed=setup_seed)

    def loss(self, terms: StepTerms, config: TrainConfig) -> torch.Tensor:
        return contrastive_loss(terms, config)
