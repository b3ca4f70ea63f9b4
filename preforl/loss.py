"""The PREFORL / CPL contrastive loss (paper eq. 3 and eq. 6).

S(ς) = Σ_t γ^t α log π(a_t | s_t) is the segment's discounted, scaled log-likelihood (the
advantage A = α log π of eq. 2 summed over the segment). Each preferred segment is contrasted
with M less preferred ones; a pair's loss is -log σ(S⁺ - λ S⁻) = softplus(λ S⁻ - S⁺).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["pair_logits", "pair_loss", "preforl_loss", "segment_scores"]


def segment_scores(
    logp: torch.Tensor, *, alpha: float, gamma: float, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """S = Σ_t γ^t α logp[..., t] over unmasked t; logp (..., k), mask (..., k) or broadcastable."""
    k = logp.shape[-1]
    discount = gamma ** torch.arange(k, dtype=logp.dtype, device=logp.device)
    weighted = alpha * discount * logp
    if mask is not None:
        weighted = torch.where(mask, weighted, torch.zeros((), dtype=logp.dtype, device=logp.device))
    return weighted.sum(-1)


def pair_logits(
    logp_pos: torch.Tensor,
    logp_neg: torch.Tensor,
    *,
    alpha: float,
    gamma: float,
    lam: float,
    mask: torch.Tensor | None = None,
    neg_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Returns (S⁺ (B,), S⁻ (B, M), logits (B, M) = S⁺ - λ S⁻), the preference logit per pair.

    ``neg_mask`` (B, k) or (B, M, k) masks negatives with their own steps (CPL's D- segments);
    by default negatives share the positive's ``mask`` (degraded copies of it).
    """
    if logp_neg.dim() == logp_pos.dim():
        logp_neg = logp_neg.unsqueeze(1)
    if logp_neg.shape[0] != logp_pos.shape[0] or logp_neg.shape[-1] != logp_pos.shape[-1]:
        raise ValueError(
            f"logp_neg must be (B, k) or (B, M, k) matching logp_pos {tuple(logp_pos.shape)}, "
            f"got {tuple(logp_neg.shape)}"
        )
    s_pos = segment_scores(logp_pos, alpha=alpha, gamma=gamma, mask=mask)
    if neg_mask is None:
        neg_mask = mask
    if neg_mask is not None and neg_mask.dim() == logp_pos.dim():
        neg_mask = neg_mask.unsqueeze(1)
    s_neg = segment_scores(logp_neg, alpha=alpha, gamma=gamma, mask=neg_mask)
    return s_pos, s_neg, s_pos.unsqueeze(1) - lam * s_neg


def pair_loss(logits: torch.Tensor) -> torch.Tensor:
    """Eq. 6 from the pairs' preference logits S⁺ - λ S⁻: the mean of -log σ(logit)."""
    return F.softplus(-logits).mean()


def preforl_loss(
    logp_pos: torch.Tensor,
    logp_neg: torch.Tensor,
    *,
    alpha: float,
    gamma: float,
    lam: float,
    mask: torch.Tensor | None = None,
    neg_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean over all B·M pairs of softplus(λ S⁻ - S⁺).

    logp_pos (B, k); logp_neg (B, k) or (B, M, k); mask (B, k) bool, True = real step;
    ``neg_mask`` as in ``pair_logits``.
    """
    _, _, logits = pair_logits(logp_pos, logp_neg, alpha=alpha, gamma=gamma, lam=lam, mask=mask,
                               neg_mask=neg_mask)
    return pair_loss(logits)
