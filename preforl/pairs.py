"""Contrastive pairs for one gradient step (Algorithm 1's inner loop, paper section 3).

PREFORL: M preferred segments ς⁺ ~ Σ(D+, k), each contrasted with one degraded copy per enabled
operator: ↓a (eq. 4, Gaussian action noise) and ↓s (eq. 5, the action of a nearby state with a
lower score, falling back to ↓a where there is none). Degraded copies keep the positive's
states, so they only carry new actions. With a finite ``ratio`` R, R degraded copies of D+ are
made once per operator and each batch picks one per segment; with ``ratio=inf`` the noise is
fresh every batch. CPL: the negatives are segments of D- trajectories, with their own states.

With ``obs=image`` the batch's states are the dataset's uint8 frames; the state degrader still
searches neighbours on the low-dimensional state vectors the dataset keeps beside them (the
paper allows feature-space distances for images; Table 11 uses ↓a only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from preforl.config import TrainConfig
from preforl.data.trajectories import TrajectoryDataset
from preforl.degrade import StateDegrader, degrade_actions
from preforl.errors import DatasetError
from preforl.segments import sample_segments


@dataclass(frozen=True)
class PairBatch:
    states: torch.Tensor  # (B, k, obs_dim) preferred segments' states, or (B, k, H, W, 3) frames
    actions: torch.Tensor  # (B, k, act_dim)
    mask: torch.Tensor  # (B, k) True = real step
    neg_actions: torch.Tensor  # (B, M, k, act_dim)
    neg_states: torch.Tensor | None = None  # like states, CPL only: negatives' own states
    neg_mask: torch.Tensor | None = None  # (B, k), CPL only


class PairSampler:
    """Samples ``PairBatch``es; the state degrader's neighbour table and any fixed degraded
    copies are built once here, from ``setup_seed``, so a resumed run rebuilds them exactly."""

    def __init__(
        self, dataset: TrajectoryDataset, config: TrainConfig, *, device: torch.device,
        setup_seed: int,
    ) -> None:
        self.config = config
        self.device = device
        self.starts, self.lengths = dataset.starts, dataset.lengths
        self.positive, self.negative = dataset.positive, dataset.negative
        if config.obs == "image" and dataset.images is None:
            raise DatasetError(
                f"obs=image needs a dataset of rendered frames, but {dataset.dataset_id!r} holds "
                f"state vectors only; collect the image dataset (e.g. python -m preforl collect "
                f"--suite metaworld --task TASK --obs image) or use obs=state"
            )
        self.observations = (dataset.images if config.obs == "image" else
                             dataset.observations).to(device)
        self.actions = dataset.actions.to(device)
        self.low = dataset.action_low.to(device)
        self.high = dataset.action_high.to(device)
        if config.algo == "cpl" and len(self.negative) == 0:
            raise DatasetError(
                f"algo=cpl contrasts D+ with failed trajectories, but {dataset.dataset_id!r} has "
                f"none (every trajectory succeeded); use algo=preforl or a dataset with failures"
            )
        # bc contrasts nothing; its pair metrics use fresh action noise, for comparison only.
        self.operators = config.operator_list if config.algo == "preforl" else ("action",)
        self.fixed_copies = config.algo == "preforl" and config.ratio != math.inf

        positive_rows = dataset.rows(self.positive)
        self.slot = torch.full((len(dataset.actions),), -1, dtype=torch.long)
        self.slot[positive_rows] = torch.arange(len(positive_rows))
        setup = torch.Generator().manual_seed(setup_seed)
        if config.algo == "preforl" and "state" in self.operators:
            self.state_actions, self.state_found = _neighbour_table(dataset, positive_rows, config)
            self.state_actions = self.state_actions.to(device)
            self.state_found = self.state_found.to(device)
        if self.fixed_copies:
            base = dataset.actions[positive_rows].expand(int(config.ratio), -1, -1)
            low, high = dataset.action_low, dataset.action_high
            self.copies = {op: degrade_actions(base, low, high, config.sigma, setup).to(device)
                           for op in self.operators}

    def sample(self, generator: torch.Generator, noise: torch.Generator) -> PairBatch:
        """One batch; ``generator`` (CPU) draws indices, ``noise`` (on ``device``) draws noise."""
        cfg = self.config
        rows, mask = self._segments(self.positive, generator)
        slots = self.slot[rows].to(self.device)
        rows, mask = rows.to(self.device), mask.to(self.device)
        states, actions = self.observations[rows], self.actions[rows]
        if cfg.algo == "cpl":
            neg_rows, neg_mask = self._segments(self.negative, generator)
            neg_rows, neg_mask = neg_rows.to(self.device), neg_mask.to(self.device)
            return PairBatch(states, actions, mask, self.actions[neg_rows].unsqueeze(1),
                             self.observations[neg_rows], neg_mask)
        if self.fixed_copies:
            copy = torch.randint(int(cfg.ratio), (len(rows), 1), generator=generator)
            copy = copy.to(self.device)
        negatives = []
        for op in self.operators:
            if self.fixed_copies:
                degraded = self.copies[op][copy, slots]
            else:
                degraded = degrade_actions(actions, self.low, self.high, cfg.sigma, noise)
            if op == "state":
                found = self.state_found[slots].unsqueeze(-1)
                degraded = torch.where(found, self.state_actions[slots], degraded)
            negatives.append(degraded)
        return PairBatch(states, actions, mask, torch.stack(negatives, dim=1))

    def _segments(
        self, trajectories: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        pick = torch.randint(len(trajectories), (self.config.batch_size,), generator=generator)
        chosen = trajectories[pick]
        return sample_segments(self.starts[chosen], self.lengths[chosen], k=self.config.k,
                               window=self.config.window, generator=generator)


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
