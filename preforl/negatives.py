"""Where an algorithm's negatives come from (paper section 3).

- ``DegradedCopies``: one degraded copy of each preferred segment per operator: ↓a (eq. 4,
  Gaussian action noise) and ↓s (eq. 5, the action of a nearby state with a lower score,
  falling back to ↓a where there is none). The copies keep the positive's states, so they only
  carry new actions. With a finite ``ratio`` R, R degraded copies of D+ are made once per
  operator and each batch picks one per segment; with ``ratio=inf`` the noise is fresh every
  batch. The state degrader's neighbour table is built once, for every D+ step.
- ``FailedSegments``: segments of D- trajectories, with their own states (CPL).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import torch

from preforl.data.trajectories import TrajectoryDataset
from preforl.degrade import StateDegrader, degrade_actions
from preforl.errors import DatasetError

if TYPE_CHECKING:
    from preforl.config import TrainConfig
    from preforl.pairs import Segments

__all__ = ["DegradedCopies", "FailedSegments", "NegativeSource", "Negatives"]


@dataclass(frozen=True)
class Negatives:
    actions: torch.Tensor  # (B, M, k, act_dim)
    states: torch.Tensor | None = None  # (B, k, ...) own states, None = the positive's
    mask: torch.Tensor | None = None  # (B, k) own steps, None = the positive's


class NegativeSource(Protocol):
    own_states: bool  # negatives have states of their own (the policy runs on them too)

    def sample(self, rows: torch.Tensor, actions: torch.Tensor, generator: torch.Generator,
               noise: torch.Generator) -> Negatives:
        """Negatives for the preferred segments at ``rows`` (B, k) with ``actions`` (B, k, A)."""
        ...


class DegradedCopies:
    """↓a and ↓s copies of the preferred segments, one per operator."""

    own_states = False

    def __init__(self, dataset: TrajectoryDataset, config: TrainConfig, segments: Segments, *,
                 operators: tuple[str, ...], ratio: float, setup_seed: int) -> None:
        device = segments.device
        self.sigma = config.sigma
        self.operators = operators
        self.copies_per_segment = None if ratio == math.inf else int(ratio)
        self.low = dataset.action_low.to(device)
        self.high = dataset.action_high.to(device)
        positive_rows = dataset.rows(dataset.positive)
        slot = torch.full((len(dataset.actions),), -1, dtype=torch.long)
        slot[positive_rows] = torch.arange(len(positive_rows))
        self.slot = slot.to(device)  # step row -> its index among the D+ steps
        setup = torch.Generator().manual_seed(setup_seed)
        if "state" in operators:
            state_actions, state_found = _neighbour_table(dataset, positive_rows, config)
            self.state_actions = state_actions.to(device)
            self.state_found = state_found.to(device)
        if self.copies_per_segment is not None:
            base = dataset.actions[positive_rows].expand(self.copies_per_segment, -1, -1)
            low, high = dataset.action_low, dataset.action_high
            self.copies = {op: degrade_actions(base, low, high, config.sigma, setup).to(device)
                           for op in operators}

    def sample(self, rows: torch.Tensor, actions: torch.Tensor, generator: torch.Generator,
               noise: torch.Generator) -> Negatives:
        slots = self.slot[rows]
        if self.copies_per_segment is not None:
            copy = torch.randint(self.copies_per_segment, (len(rows), 1), generator=generator)
            copy = copy.to(rows.device)
        degraded_copies = []
        for op in self.operators:
            if self.copies_per_segment is not None:
                degraded = self.copies[op][copy, slots]
            else:
                degraded = degrade_actions(actions, self.low, self.high, self.sigma, noise)
            if op == "state":
                found = self.state_found[slots].unsqueeze(-1)
                degraded = torch.where(found, self.state_actions[slots], degraded)
            degraded_copies.append(degraded)
        return Negatives(torch.stack(degraded_copies, dim=1))


class FailedSegments:
    """Segments of D- trajectories, one per preferred segment."""

    own_states = True

    def __init__(self, dataset: TrajectoryDataset, segments: Segments) -> None:
        if len(dataset.negative) == 0:
            raise DatasetError(
                f"algo=cpl contrasts D+ with failed trajectories, but {dataset.dataset_id!r} has "
                f"none (every trajectory succeeded); use algo=preforl or a dataset with failures"
            )
        self.failed = dataset.negative
        self.segments = segments

    def sample(self, rows: torch.Tensor, actions: torch.Tensor, generator: torch.Generator,
               noise: torch.Generator) -> Negatives:
        neg_rows, neg_mask = self.segments.sample(self.failed, generator)
        return Negatives(self.segments.actions[neg_rows].unsqueeze(1),
                         self.segments.observations[neg_rows], neg_mask)


def _neighbour_table(
    dataset: TrajectoryDataset, positive_rows: torch.Tensor, config: TrainConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """↓s for every D+ step at once: the pool is D- (all of D when D- is empty, then a state
    never takes a neighbour from its own trajectory), scored by the per-step reward (Table 10:
    a neighbour must have at least 10% less reward)."""
    trajectory = torch.repeat_interleave(torch.arange(len(dataset.lengths)), dataset.lengths)
    pool = dataset.rows(dataset.negative) if len(dataset.negative) else torch.arange(
        len(dataset.actions))
    degrader = StateDegrader(
        dataset.observations[pool], dataset.actions[pool], dataset.rewards[pool],
        n_neighbors=config.n_neighbors, nprobe=config.nprobe, margin=config.margin,
        pool_groups=trajectory[pool],
    )
    return degrader.degrade(dataset.observations[positive_rows], dataset.rewards[positive_rows],
                            groups=trajectory[positive_rows])
