"""ResNet-50 (He et al., 2015), the image encoder of the paper's MetaWorld runs (appendix H.2,
Table 11), written here so that torchvision stays optional.

Parameter and buffer names are torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1``, ...,
``layer4.2.downsample``...), so its published ImageNet state dict ``resnet50-11ad3fa6.pth``
loads strictly once its classifier ``fc`` is dropped: the encoder ends at the global average
pool and gives 2048 features. The stride sits on the 3x3 convolution of each stage's first
bottleneck (torchvision's "v1.5"). The adaptive pool takes any input size; 84x84 frames end as
3x3 maps before it.

Weights are looked up, in order, at ``$PREFORL_RESNET50_WEIGHTS`` and at torchvision's cache,
``$TORCH_HOME/hub/checkpoints/resnet50-11ad3fa6.pth`` (``TORCH_HOME`` defaults to
``~/.cache/torch``). A missing file is an error that says where to get it, and so is a file
that is not that checkpoint (an interrupted download, a page saved in its place): one line
naming the file and the fix, at every command that reads it, never torch's traceback. Random
initialisation is only ever an explicit choice (``pretrained=false``).
"""

from __future__ import annotations

import os
import pickle
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, cast

import torch
from torch import nn

from preforl.errors import PreforlError

if TYPE_CHECKING:
    from preforl.config import TrainConfig

__all__ = ["Bottleneck", "FEATURES", "ResNet50", "WEIGHTS_ENV", "WEIGHTS_FILE",
           "load_imagenet_weights", "needs_imagenet_weights", "weights_path"]

WEIGHTS_FILE = "resnet50-11ad3fa6.pth"
WEIGHTS_URL = f"https://download.pytorch.org/models/{WEIGHTS_FILE}"
WEIGHTS_ENV = "PREFORL_RESNET50_WEIGHTS"
FEATURES = 2048
STAGES = ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2))  # (width, blocks, stride)
EXPANSION = 4


class Bottleneck(nn.Module):
    """1x1 reduce -> 3x3 (strided) -> 1x1 expand, each with batch norm, plus the shortcut."""

    def __init__(self, in_channels: int, width: int, stride: int) -> None:
        super().__init__()
        out_channels = width * EXPANSION
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return cast(torch.Tensor, self.relu(self.bn3(self.conv3(out)) + shortcut))


class ResNet50(nn.Module):
    """The ResNet-50 trunk without its classifier: (N, 3, H, W) normalised RGB -> (N, 2048)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        channels = 64
        for index, (width, blocks, stride) in enumerate(STAGES, start=1):
            stage = []
            for block in range(blocks):
                stage.append(Bottleneck(channels, width, stride if block == 0 else 1))
                channels = width * EXPANSION
            setattr(self, f"layer{index}", nn.Sequential(*stage))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        for module in self.modules():  # He initialisation, as torchvision's random init
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for index in range(1, len(STAGES) + 1):
            x = getattr(self, f"layer{index}")(x)
        return torch.flatten(self.avgpool(x), 1)


def weights_path() -> Path:
    """Where the ImageNet weights are read from (see the module docstring)."""
    explicit = os.environ.get(WEIGHTS_ENV)
    if explicit:
        return Path(explicit).expanduser()
    return Path(torch.hub.get_dir()) / "checkpoints" / WEIGHTS_FILE


def needs_imagenet_weights(config: TrainConfig) -> bool:
    """Whether ``config``'s policy starts from the ImageNet weights (``load_imagenet_weights``)."""
    return config.obs == "image" and config.encoder == "resnet50" and config.pretrained


def load_imagenet_weights(model: ResNet50, path: str | Path | None = None) -> Path:
    """Loads torchvision's ImageNet state dict into ``model`` strictly, without ``fc``; returns
    the file read. A missing file, or one torch cannot read as a checkpoint, raises
    ``PreforlError`` naming it and the fix."""
    path = Path(path) if path is not None else weights_path()
    download = (f"download {WEIGHTS_URL} to that path (e.g. curl -L --create-dirs -o {path} "
                f"{WEIGHTS_URL}), or point {WEIGHTS_ENV} at a copy of {WEIGHTS_FILE}")
    if not path.is_file():
        raise PreforlError(f"ResNet-50 ImageNet weights not found at {path}: {download}; to "
                           f"train from random weights instead, set pretrained=false")
    try:
        with warnings.catch_warnings():  # a file that is no checkpoint: its pickle protocol
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    # a truncated checkpoint: RuntimeError (its zip has no directory) or EOFError (empty);
    # any other file: UnpicklingError
    except (RuntimeError, EOFError, pickle.UnpicklingError) as error:
        reason = str(error).strip().partition("\n")[0].partition(". ")[0] or type(error).__name__
        raise PreforlError(f"{path} ({path.stat().st_size} bytes) is not a checkpoint ({reason}): "
                           f"an interrupted download? Delete it and {download}") from None
    state = {name: value for name, value in state.items() if not name.startswith("fc.")}
    model.load_state_dict(state, strict=True)
    return path
