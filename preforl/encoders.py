"""Image encoders for image observations (paper section 4, MetaWorld; appendix H.2).

An encoder maps uint8 RGB frames (..., H, W, 3), the layout the dataset and the renderer give,
to features (..., out_dim), and is trained with the policy (not frozen). It normalises in the
model: ``resnet50`` with ImageNet's channel mean and std (its weights expect that), ``conv`` to
[-0.5, 0.5]. The (N, H, W, 3) -> (N, 3, H, W) permute is a view whose memory is channels-last,
the layout oneDNN's CPU convolutions run fastest in, so the weights are kept channels-last too.

- ``conv``: the Nature-DQN convolution stack (8x8/4, 4x4/2, 3x3/1; 32-64-64 channels; 84x84
  -> 64x7x7 = 3136 features), the CPU default: ~17 MFLOP per frame, against ResNet-50's ~0.6
  GFLOP at 84x84.
- ``resnet50``: ``preforl.resnet.ResNet50`` (2048 features), randomly initialised here; the
  trainer loads the ImageNet weights when ``pretrained`` is set.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

from preforl.resnet import FEATURES as RESNET_FEATURES
from preforl.resnet import ResNet50

__all__ = ["ImageEncoder", "build_encoder", "conv_trunk"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageEncoder(nn.Module):
    """uint8 frames (..., H, W, 3) -> features (..., out_dim) through ``trunk``."""

    pixel_mean: torch.Tensor
    pixel_std: torch.Tensor

    def __init__(self, trunk: nn.Module, out_dim: int, mean: tuple[float, ...],
                 std: tuple[float, ...]) -> None:
        super().__init__()
        # Module.to takes memory_format, which torch's overloads of it leave out
        self.trunk = trunk.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.out_dim = out_dim
        # Non-persistent: the trunk's state dict stays exactly torchvision's for resnet50.
        self.register_buffer("pixel_mean", 255 * torch.tensor(mean).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("pixel_std", 255 * torch.tensor(std).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        leading = frames.shape[:-3]
        x = frames.reshape(-1, *frames.shape[-3:]).permute(0, 3, 1, 2)
        x = (x.float() - self.pixel_mean) / self.pixel_std
        return cast(torch.Tensor, self.trunk(x).reshape(*leading, -1))


def conv_trunk() -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(3, 32, 8, stride=4), nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
        nn.Flatten(),
    )


def build_encoder(name: str, image_size: int) -> ImageEncoder:
    """``conv`` or ``resnet50`` for square ``image_size`` frames (weights: random init)."""
    if name == "resnet50":
        return ImageEncoder(ResNet50(), RESNET_FEATURES, IMAGENET_MEAN, IMAGENET_STD)
    if name == "conv":
        trunk = conv_trunk()
        with torch.no_grad():
            out_dim = trunk(torch.zeros(1, 3, image_size, image_size)).shape[1]
        return ImageEncoder(trunk, out_dim, (0.5, 0.5, 0.5), (1.0, 1.0, 1.0))
    raise ValueError(f"encoder must be conv or resnet50, got {name!r}")
