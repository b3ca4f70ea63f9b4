"""What every algorithm is: the negatives it contrasts D+ segments with, and the loss it
minimises over one batch (paper section 3).

The trainer runs the policy once over a ``PairBatch`` and hands the algorithm the step's
``StepTerms``: the positive segments' log-likelihoods and, for every pair, the preference
logit S⁺ - λ S⁻ of eq. 3. An algorithm picks its negatives (``negatives``), turns the terms
into its loss (``loss``) and may report extra metrics (``metrics``). One may declare
hyperparameters of its own (``Algorithm.Hyperparameters``) beside ``TrainConfig``'s.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import torch

from preforl.loss import pair_loss
from preforl.policy import policy_std

if TYPE_CHECKING:
    from preforl.config import TrainConfig
    from preforl.data.trajectories import TrajectoryDataset
    from preforl.negatives import NegativeSource
    from preforl.pairs import Segments

__all__ = ["Algorithm", "StepTerms", "contrastive_loss"]


@dataclass(frozen=True)
class StepTerms:
    """One step's log-likelihoods and pair logits, in fp32."""

    logp_pos: torch.Tensor  # (B, k) log π(a|s) of the preferred segments' steps
    s_pos: torch.Tensor  # (B,) S⁺ = Σ_t γ^t α log π over real steps
    s_neg: torch.Tensor  # (B, M) S⁻ of each negative
    logits: torch.Tensor  # (B, M) S⁺ - λ S⁻, the preference logit of each pair
    mask: torch.Tensor  # (B, k) True = real step
    pos_mean: torch.Tensor  # (B, k, A) the policy's mean action on the preferred states
    pos_log_std: torch.Tensor | None  # (B, k, A), None for policy=fixed_var
    actions: torch.Tensor  # (B, k, A) the preferred segments' actions

    @property
    def steps(self) -> torch.Tensor:
        """The number of real (unmasked) steps in the batch."""
        return self.mask.float().sum()

    @property
    def pair_loss(self) -> torch.Tensor:
        """Eq. 6: the mean of softplus(λ S⁻ - S⁺) over all pairs."""
        return pair_loss(self.logits)

    @property
    def bc_loss(self) -> torch.Tensor:
        """Negative log-likelihood of the preferred steps (MSE under policy=fixed_var)."""
        return -(self.logp_pos * self.mask.float()).sum() / self.steps


def contrastive_loss(terms: StepTerms, config: TrainConfig) -> torch.Tensor:
    """The pair loss, plus ``bc_coeff`` x BC when the config asks for it (CPL's cpl_bc)."""
    if config.bc_coeff:
        return terms.pair_loss + config.bc_coeff * terms.bc_loss
    return terms.pair_loss


class Algorithm(ABC):
    """A training objective, chosen by ``TrainConfig.algo`` from ``preforl.algorithms``: a
    built-in's name, an installed package's entry point or an import path ``module:Class``.
    It is built with no arguments, once per process.

    Its own hyperparameters, if it has any, are a frozen dataclass set as the class attribute
    ``Hyperparameters``, one field per hyperparameter, each with a default (bool, int, float
    or str: the type ``--set`` values are parsed to) and a help text::

        class WeightedBc(Algorithm):
            @dataclass(frozen=True)
            class Hyperparameters:
                weight: float = field(default=1.0, metadata={"help": "scale of the BC loss"})

                def __post_init__(self) -> None:  # checks: a ConfigError says what is wrong
                    if self.weight <= 0:
                        raise ConfigError(f"weight must be > 0, got {self.weight}")

            def loss(self, terms, config):
                return config.algo_params.weight * terms.bc_loss

    Their names are ``--set``/``--grid`` names and MLflow params like ``TrainConfig``'s (so none
    may be one of those), ``train --algo NAME --help`` lists them, and the methods read the
    run's values as ``config.algo_params``, an instance of ``Hyperparameters``.
    """

    name: ClassVar[str]  # a built-in's key in ALGORITHMS (one from outside goes by its reference)
    # Whether it contrasts D+ with failed trajectories, so needs a dataset that has some
    # (a suite may keep a separate one for it: ``Suite.failures_dataset``).
    needs_failures: ClassVar[bool] = False
    # Its own hyperparameters (see above); None: only TrainConfig's.
    Hyperparameters: ClassVar[type[Any] | None] = None

    @abstractmethod
    def negatives(self, dataset: TrajectoryDataset, config: TrainConfig, segments: Segments, *,
                  setup_seed: int) -> NegativeSource:
        """Where the step's negatives come from; built once per run, from ``setup_seed``."""

    @abstractmethod
    def loss(self, terms: StepTerms, config: TrainConfig) -> torch.Tensor:
        """The scalar this algorithm minimises."""

    def metrics(self, terms: StepTerms, loss: torch.Tensor) -> dict[str, torch.Tensor]:
        """Detached ``train/*`` metrics of the step; every algorithm reports the same set, so
        their runs compare in one table."""
        with torch.no_grad():
            mask = terms.mask.float()
            steps = mask.sum()
            squared_error = ((terms.pos_mean - terms.actions) ** 2).mean(-1)
            std = policy_std(terms.pos_log_std).to(mask.device)
            if std.dim():
                std = (std.mean(-1) * mask).sum() / steps
            return {
                "train/loss": loss.detach(),
                "train/pair_loss": terms.pair_loss.detach(),
                "train/bc_loss": terms.bc_loss.detach(),
                "train/accuracy": (terms.logits > 0).float().mean(),
                "train/s_pos": terms.s_pos.mean(),
                "train/s_neg": terms.s_neg.mean(),
                "train/pair_weight": torch.sigmoid(-terms.logits).mean(),
                "train/action_mse": (squared_error * mask).sum() / steps,
                "train/policy_std": std,
            }
