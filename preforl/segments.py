"""Representative segments Σ(τ, k) (paper section 2).

A segment is k time indices of one trajectory, strictly increasing, drawn uniformly from a
contiguous window of ``min(window, T)`` steps placed uniformly in the trajectory. A trajectory
shorter than k gives all of its steps followed by masked padding (mask False). Everything is
batched: one call samples the whole batch with tensor ops.
"""

from __future__ import annotations

import torch

__all__ = ["sample_segments"]


def sample_segments(
    starts: torch.Tensor,
    lengths: torch.Tensor,
    *,
    k: int,
    window: int,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Samples one segment per trajectory.

    starts, lengths: (B,) int64, the first row and length of each sampled trajectory.
    Returns rows (B, k) int64 into the flat step tensors, and mask (B, k) bool (True = real
    step). Masked entries repeat the trajectory's last row of the window, so they stay valid
    indices.
    """
    if k < 1 or window < k:
        raise ValueError(f"need 1 <= k <= window, got k={k}, window={window}")
    batch = lengths.shape[0]
    span = torch.clamp(lengths, max=window)  # the window's length, min(window, T)
    offset = (torch.rand(batch, generator=generator) * (lengths - span + 1)).long()
    columns = max(int(span.max()), k)
    position = torch.arange(columns).expand(batch, columns)
    # Uniform keys for the window's positions, +inf past its end: the k smallest keys are a
    # uniform k-subset of the window, or the whole window padded with masked positions.
    keys = torch.rand(batch, columns, generator=generator)
    keys = keys.masked_fill(position >= span.unsqueeze(1), float("inf"))
    chosen = keys.topk(k, dim=1, largest=False).indices.sort(dim=1).values
    mask = chosen < span.unsqueeze(1)
    chosen = torch.minimum(chosen, (span - 1).unsqueeze(1))
    rows = (starts + offset).unsqueeze(1) + chosen
    return rows, mask
