"""MLP policies π(a|s) with the two log-prob parameterisations the loss can use.

- ``fixed_var`` (CPL's reference form): log π(a|s) = -‖μ(s) - a‖², no learned std. This is a
  Gaussian with variance 1/2 per dimension, without its normaliser; BC under it is MSE.
- ``gaussian``: a state-dependent, clamped log-std; log π is the full Gaussian log-density and
  BC is the negative log-likelihood.

With λ < 1 the PREFORL loss is not invariant to the log-prob normaliser, so this choice changes
what the method learns (docs/architecture.md, "Policy forms"). The mean is tanh-bounded to the
action range. One forward pass gives (μ, log σ) for a batch of states; ``log_prob`` then scores
any number of candidate actions per state, so every degraded copy of a segment reuses the
positive's pass.

With an ``encoder`` (``preforl.encoders``: ``conv`` | ``resnet50``) the policy sees only uint8
RGB frames (..., H, W, 3) and the MLP runs on their features; ``obs_dim`` is then unused (0).
The encoder is part of the one pass, so each positive frame is encoded once per step however
many degraded copies share it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from preforl.encoders import build_encoder
from preforl.resnet import load_imagenet_weights, needs_imagenet_weights

if TYPE_CHECKING:
    from preforl.config import TrainConfig
    from preforl.data.trajectories import TrajectoryDataset

__all__ = ["MLPPolicy", "as_observations", "build_policy", "log_prob", "policy_std"]

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
FIXED_VAR_STD = math.sqrt(0.5)  # the std implied by log π = -‖μ - a‖²


class MLPPolicy(nn.Module):
    action_center: torch.Tensor
    action_half_range: torch.Tensor

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        *,
        kind: str,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        encoder: str | None = None,
        image_size: int = 84,
    ) -> None:
        super().__init__()
        self.init_args = {"obs_dim": obs_dim, "act_dim": act_dim, "hidden": tuple(hidden),
                          "kind": kind, "action_low": action_low, "action_high": action_high,
                          "encoder": encoder, "image_size": image_size}
        if kind not in ("fixed_var", "gaussian"):
            raise ValueError(f"policy kind must be fixed_var or gaussian, got {kind!r}")
        self.kind = kind
        self.act_dim = act_dim
        self.encoder = None if encoder is None else build_encoder(encoder, image_size)
        layers: list[nn.Module] = []
        width = obs_dim if self.encoder is None else self.encoder.out_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        outputs = act_dim * (2 if kind == "gaussian" else 1)
        layers.append(nn.Linear(width, outputs))
        # nn.Sequential here; evaluation's inference_layout swaps in an InferenceMLP
        self.net: nn.Module = nn.Sequential(*layers)
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_center", (high + low) / 2)
        self.register_buffer("action_half_range", (high - low) / 2)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns (mean, log_std) in fp32; log_std is None for ``fixed_var``. ``obs`` is
        (..., obs_dim) float, or (..., H, W, 3) uint8 frames with an encoder."""
        return self.head(obs if self.encoder is None else self.encoder(obs))

    def head(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``forward`` after the encoder: (mean, log_std) from states or image features."""
        out = self.net(features).float()
        raw_mean = out[..., : self.act_dim]
        mean = self.action_center + self.action_half_range * torch.tanh(raw_mean)
        if self.kind == "fixed_var":
            return mean, None
        log_std = out[..., self.act_dim :].clamp(LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action used in evaluation: the mean."""
        return self.forward(obs)[0]


def build_policy(config: TrainConfig, dataset: TrajectoryDataset) -> MLPPolicy:
    """The policy ``config`` asks for, sized for ``dataset`` (an image encoder sees its frames;
    ResNet-50 starts from the ImageNet weights unless ``pretrained=false``)."""
    image = config.obs == "image"
    policy = MLPPolicy(
        0 if image else dataset.obs_dim, dataset.act_dim, config.hidden, kind=config.policy,
        action_low=dataset.action_low, action_high=dataset.action_high,
        encoder=config.encoder if image else None,
        image_size=dataset.images.shape[1] if image and dataset.images is not None else 84,
    )
    if needs_imagenet_weights(config):
        assert policy.encoder is not None
        load_imagenet_weights(policy.encoder.trunk)
    return policy


def as_observations(batch: np.ndarray) -> torch.Tensor:
    """An env observation batch as the policy's input: uint8 frames stay uint8 (the encoder
    normalises them), anything else becomes float32."""
    tensor = torch.as_tensor(batch)
    return tensor if tensor.dtype == torch.uint8 else tensor.float()


def log_prob(mean: torch.Tensor, log_std: torch.Tensor | None, actions: torch.Tensor) -> torch.Tensor:
    """log π(a|s) summed over action dimensions, in fp32.

    mean, log_std (..., A); actions broadcastable to them with extra leading dims, e.g. mean
    (B, 1, k, A) against actions (B, M, k, A).
    """
    diff = actions.float() - mean
    if log_std is None:
        return -(diff * diff).sum(-1)
    z = diff * torch.exp(-log_std)
    return (-0.5 * z * z - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * diff.shape[-1]


def policy_std(log_std: torch.Tensor | None) -> torch.Tensor:
    """Per-dimension std, the fixed one for ``fixed_var``."""
    if log_std is None:
        return torch.tensor(FIXED_VAR_STD)
    return log_std.exp()
