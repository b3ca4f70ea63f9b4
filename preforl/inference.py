"""How an evaluated policy runs: on the CPU, its MLP as ``InferenceMLP``, one prepacked
matmul kernel per layer (bf16 or fp32); on an accelerator, the trained module under bf16
autocast where it trained that way. The values are the policy's, up to rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any, cast

import torch

from preforl.policy import MLPPolicy

__all__ = ["InferenceMLP", "PackedBf16Layer", "PackedFp32Layer", "RowMajorLayer",
           "bf16_kernels_available", "inference_autocast", "inference_layout",
           "resolve_precision"]


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``auto`` as the precision that is fast on ``device``: bf16 where its matmuls have bf16
    kernels (a CUDA GPU that supports bf16; a CPU with AVX-512 BF16 or AMX), else fp32. On a
    CPU without them bf16 is emulated: measured 37x slower than fp32 on a 2-core AVX2 EPYC
    (docs/benchmarks.md). ``fp32`` and ``bf16`` are kept as asked."""
    if precision != "auto":
        return precision
    device = torch.device(device)
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if device.type == "cpu" and bf16_kernels_available() else "fp32"


def inference_layout(policy: MLPPolicy, precision: str, batch_size: int,
                     device: str | torch.device = "cpu") -> MLPPolicy:
    """The evaluated policy (same values up to rounding). On the CPU its MLP becomes an
    ``InferenceMLP``; the encoder, the action squashing and the returned actions stay fp32. On
    an accelerator it is the module as it trained, moved there (one batched call costs a few
    kernel launches, and a bf16 policy runs under autocast as in training)."""
    if torch.device(device).type != "cpu":
        return policy.to(device)
    # net is still the policy's own nn.Sequential: a policy is laid out once
    policy.net = InferenceMLP(cast(torch.nn.Sequential, policy.net),
                              resolve_precision(precision, device), batch_size)
    return policy


def inference_autocast(device: torch.device, precision: str) -> AbstractContextManager[Any]:
    """bf16 autocast for a bf16 policy on an accelerator (on the CPU ``InferenceMLP`` casts)."""
    if device.type != "cpu" and resolve_precision(precision, device) == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


class InferenceMLP(torch.nn.Module):
    """``MLPPolicy.net`` ((Linear, ReLU)*n, Linear) for small-batch CPU inference: one kernel
    call per layer and little else, since at evaluation's batch sizes (10-50 rows) a call's
    fixed cost is a large part of the MLP's time. A layer of at least ``WIDE`` weights gets its
    weight reordered once, up front, into the blocked layout its GEMM kernel reads (a plain
    weight is repacked on every call); ``batch_size`` is the row count the layout is picked for,
    any other count gives the same results.

    ``precision="bf16"`` (a policy trained under bf16 autocast, whose matmuls were computed in
    bf16), where oneDNN has bf16 kernels and the widest layer has at least ``WIDE`` weights:
    every layer is a prepacked bf16 oneDNN matmul with the ReLU fused. Otherwise fp32: MKL's
    prepacked GEMM for wide layers, ``addmm`` on row-major (in, out) weights for the others
    (faster than on transposed (out, in) ones), the ReLU in place.

    ``WIDE`` is where bf16 and fp32 cross on the CPU (small bf16 calls cost more than their
    matmuls), and where MKL's prepacking starts to pay (benchmarks/evaluate.py measures them)."""

    WIDE = 512 * 512

    def __init__(self, net: torch.nn.Sequential, precision: str, batch_size: int) -> None:
        super().__init__()
        linears = [layer for layer in net if isinstance(layer, torch.nn.Linear)]
        self.bf16 = (precision == "bf16" and bf16_kernels_available()
                     and max(layer.weight.numel() for layer in linears) >= self.WIDE)
        last = len(linears) - 1
        self.layers = [self._layer(layer.weight.detach().float(), layer.bias.detach().float(),
                                   batch_size, relu=index < last)
                       for index, layer in enumerate(linears)]

    def _layer(self, weight: torch.Tensor, bias: torch.Tensor, batch_size: int,
               relu: bool) -> Callable[[torch.Tensor], torch.Tensor]:
        if self.bf16:
            return PackedBf16Layer(weight, bias, batch_size, relu)
        if weight.numel() >= self.WIDE and torch.backends.mkl.is_available():
            return PackedFp32Layer(weight, bias, batch_size, relu)
        return RowMajorLayer(weight, bias, relu)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(rows, in) -> (rows, out), fp32 in and out."""
        if self.bf16:
            x = x.bfloat16()
        for layer in self.layers:
            x = layer(x)
        return x.float()


class PackedBf16Layer:
    """Linear (+ ReLU) as oneDNN's bf16 matmul on a prepacked weight, the ReLU fused."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, batch_size: int,
                 relu: bool) -> None:
        self.weight = torch.ops.mkldnn._reorder_linear_weight(weight.bfloat16(), batch_size)
        self.bias = bias.bfloat16()
        self.activation = "relu" if relu else "none"

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return cast(torch.Tensor, torch.ops.mkldnn._linear_pointwise(
            x, self.weight, self.bias, self.activation, [], ""))


class PackedFp32Layer:
    """Linear (+ ReLU) as MKL's fp32 GEMM on a prepacked weight."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, batch_size: int,
                 relu: bool) -> None:
        self.packed = torch.ops.mkl._mkl_reorder_linear_weight(weight, batch_size)
        self.weight, self.bias, self.batch_size, self.relu = weight, bias, batch_size, relu

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        out = cast(torch.Tensor, torch.ops.mkl._mkl_linear(
            x, self.packed, self.weight, self.bias, self.batch_size))
        return out.relu_() if self.relu else out


class RowMajorLayer:
    """Linear (+ ReLU) as ``addmm`` on the weight stored row-major as (in, out)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, relu: bool) -> None:
        self.weight, self.bias, self.relu = weight.t().contiguous(), bias, relu

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.addmm(self.bias, x, self.weight)
        return x.relu_() if self.relu else x


def bf16_kernels_available() -> bool:
    """Whether this CPU's oneDNN has bf16 matmul kernels (AVX-512 BF16 or AMX)."""
    return cast(bool, torch.backends.mkldnn.is_available()
                and torch.ops.mkldnn._is_mkldnn_bf16_supported())
