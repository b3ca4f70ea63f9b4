"""The PREFORL loss against an independent float64 reference (loops, no torch ops)."""

import math

import numpy as np
import pytest
import torch

from preforl.degrade import degrade_actions
from preforl.loss import pair_logits, preforl_loss
from preforl.policy import log_prob


def reference_loss(logp_pos, logp_neg, alpha, gamma, lam, mask):
    """Plain-python eq. 6: mean over pairs of -log(e^{S+} / (e^{S+} + e^{λ S-}))."""
    batch, pairs, k = logp_neg.shape
    total = 0.0
    for b in range(batch):
        s_pos = sum(gamma**t * alpha * logp_pos[b, t] for t in range(k) if mask[b, t])
        for m in range(pairs):
            s_neg = sum(gamma**t * alpha * logp_neg[b, m, t] for t in range(k) if mask[b, t])
            total += -math.log(math.exp(s_pos) / (math.exp(s_pos) + math.exp(lam * s_neg)))
    return total / (batch * pairs)


def reference_grad_pos(logp_pos, logp_neg, alpha, gamma, lam, mask):
    """d loss / d logp_pos[b, t] = -Σ_m σ(λ S⁻ - S⁺) γ^t α mask / (B M)."""
    batch, pairs, k = logp_neg.shape
    grad = np.zeros_like(logp_pos)
    discount = gamma ** np.arange(k)
    for b in range(batch):
        s_pos = np.sum(discount * alpha * logp_pos[b] * mask[b])
        for m in range(pairs):
            s_neg = np.sum(discount * alpha * logp_neg[b, m] * mask[b])
            weight = 1 / (1 + math.exp(-(lam * s_neg - s_pos)))
            grad[b] -= weight * discount * alpha * mask[b] / (batch * pairs)
    return grad


@pytest.mark.parametrize("pairs", [1, 3])
@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_loss_matches_float64_reference_with_mask_and_many_negatives(pairs, gamma):
    rng = np.random.default_rng(0)
    batch, k, alpha, lam = 4, 7, 0.3, 0.5
    logp_pos = rng.normal(-1, 2, (batch, k))
    logp_neg = rng.normal(-3, 2, (batch, pairs, k))
    mask = rng.random((batch, k)) > 0.3
    mask[:, 0] = True
    expected = reference_loss(logp_pos, logp_neg, alpha, gamma, lam, mask)

    pos = torch.tensor(logp_pos, requires_grad=True)
    neg = torch.tensor(logp_neg if pairs > 1 else logp_neg[:, 0], requires_grad=True)
    loss = preforl_loss(pos, neg, alpha=alpha, gamma=gamma, lam=lam, mask=torch.tensor(mask))
    assert loss.item() == pytest.approx(expected, rel=1e-12)

    loss.backward()
    np.testing.assert_allclose(pos.grad.numpy(),
                               reference_grad_pos(logp_pos, logp_neg, alpha, gamma, lam, mask),
                               rtol=1e-10, atol=1e-14)
    assert torch.autograd.gradcheck(
        lambda p, n: preforl_loss(p, n, alpha=alpha, gamma=gamma, lam=lam,
                                  mask=torch.tensor(mask)),
        (pos.detach().requires_grad_(), neg.detach().requires_grad_()))
    # Masked steps get no gradient, on either side.
    assert (pos.grad.numpy()[~mask] == 0).all()
    neg_grad = neg.grad.numpy().reshape(batch, pairs, k)
    assert (neg_grad[np.broadcast_to(~mask[:, None], neg_grad.shape)] == 0).all()


def test_hand_checked_case():
    # One pair, k=2, α=1, γ=0.5: S+ = -1 + 0.5·-2 = -2; S- = -4 + 0.5·-4 = -6; λ=0.5:
    # loss = softplus(0.5·-6 - -2) = softplus(-1) = log(1 + e^-1).
    pos = torch.tensor([[-1.0, -2.0]], dtype=torch.float64)
    neg = torch.tensor([[-4.0, -4.0]], dtype=torch.float64)
    loss = preforl_loss(pos, neg, alpha=1.0, gamma=0.5, lam=0.5)
    assert loss.item() == pytest.approx(math.log1p(math.exp(-1)), rel=1e-14)


def test_extreme_scores_are_finite():
    pos = torch.full((2, 100), -1e4, dtype=torch.float32, requires_grad=True)
    neg = torch.zeros((2, 2, 100))
    loss = preforl_loss(pos, neg, alpha=1.0, gamma=1.0, lam=1.0)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(pos.grad).all()
    assert loss.item() == pytest.approx(1e6, rel=1e-6)


def test_cpl_negatives_use_their_own_mask():
    pos = torch.tensor([[-1.0, -1.0, -1.0]], dtype=torch.float64)
    neg = torch.tensor([[-2.0, -2.0, -100.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True]])
    neg_mask = torch.tensor([[True, True, False]])
    s_pos, s_neg, logits = pair_logits(pos, neg, alpha=1.0, gamma=1.0, lam=1.0, mask=mask,
                                       neg_mask=neg_mask)
    assert s_pos.item() == -3.0 and s_neg.item() == -4.0 and logits.item() == 1.0


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="logp_neg"):
        preforl_loss(torch.zeros(2, 5), torch.zeros(3, 5), alpha=1, gamma=1, lam=1)


@pytest.mark.parametrize("form", ["fixed_var", "gaussian"])
def test_lambda_one_leaves_the_policy_mean_unanchored_on_degraded_copies(form):
    """PREFORL's negatives keep the positive's states (↓a and ↓s, eq. 5). Then at λ = 1 the pair
    logit S⁺ - S⁻ is affine in the policy mean μ (its Hessian is 0, its gradient the constant
    α (a⁺ - a⁻) / v, v the variance scale): nothing pulls μ toward the demonstrated actions.
    At λ < 1 it is strictly concave, Hessian -α (1 - λ) / v, with its maximum at
    (a⁺ - λ a⁻) / (1 - λ): the (1 - λ) S⁺ part is BC. Hand-derived for a shared std
    (fixed_var: log π = -‖μ - a‖², v = 1/2)."""
    generator = torch.Generator().manual_seed(0)
    k, act_dim, alpha = 5, 3, 0.1
    # float32 values, since log_prob reads the actions in fp32
    a_pos = (torch.rand(k, act_dim, generator=generator) * 2 - 1).double()
    a_neg = (torch.rand(k, act_dim, generator=generator) * 2 - 1).double()
    log_std = None if form == "fixed_var" else torch.randn(k, act_dim, generator=generator).double()
    variance = torch.full((k, act_dim), 0.5, dtype=torch.float64) if log_std is None \
        else torch.exp(2 * log_std)

    def logit(mean, lam):
        logp_pos = log_prob(mean, log_std, a_pos).unsqueeze(0)
        logp_neg = log_prob(mean, log_std, a_neg).unsqueeze(0)
        return pair_logits(logp_pos, logp_neg, alpha=alpha, gamma=1.0, lam=lam)[2].sum()

    def gradient(mean, lam):
        mean = mean.clone().requires_grad_(True)
        return torch.autograd.grad(logit(mean, lam), mean)[0]

    means = [torch.zeros(k, act_dim, dtype=torch.float64),
             torch.randn(k, act_dim, generator=generator).double()]
    hessian = torch.autograd.functional.hessian(lambda m: logit(m, 1.0), means[1])
    assert torch.count_nonzero(hessian.abs() > 1e-12) == 0
    for mean in means:
        torch.testing.assert_close(gradient(mean, 1.0), alpha * (a_pos - a_neg) / variance)
        expected = alpha * (((a_neg - mean) ** 2 - (a_pos - mean) ** 2) / (2 * variance)).sum()
        torch.testing.assert_close(logit(mean, 1.0), expected)  # the normaliser cancels

    lam = 0.5
    hessian = torch.autograd.functional.hessian(lambda m: logit(m, lam), means[1])
    torch.testing.assert_close(hessian.reshape(k * act_dim, k * act_dim),
                               torch.diag((-alpha * (1 - lam) / variance).flatten()))
    maximiser = (a_pos - lam * a_neg) / (1 - lam)
    torch.testing.assert_close(gradient(maximiser, lam), torch.zeros_like(maximiser))


def test_noised_copies_make_the_expected_gradient_a_reweighted_bc_gradient():
    """↓a alone (a⁻ = a⁺ + ε, ε ~ N(0, s² I), the positive's states; γ = 1, fixed_var): since a
    pair's weight depends on ε only through ‖a⁺ + ε - μ‖², the expected gradient of its loss in μ
    is -c (a⁺ - μ) with one c > 0 per segment, BC's own direction; Stein's lemma gives it as
    -2α [(1 - λ) E f (a⁺ - μ) + 2λ²α s² E f (1 - f) (a⁺ + ε - μ)], f = σ(λS⁻ - S⁺), so at λ = 1
    the pull is of order α²s². Monte Carlo over the product's ↓a operator, with mirrored noise
    (ε, -ε) to cancel the first-order noise; actions at a bound (the operator clips) break it."""
    k, act_dim, alpha, sigma, samples = 4, 2, 0.1, 0.1, 100_000
    noise_std = sigma * 2  # the action range is [-1, 1]
    low = torch.full((act_dim,), -1.0, dtype=torch.float64)
    high = torch.full((act_dim,), 1.0, dtype=torch.float64)
    generator = torch.Generator().manual_seed(0)
    a_pos = (torch.rand(k, act_dim, generator=generator).double() - 0.5) * 0.6
    mean = a_pos + 0.3 * torch.randn(k, act_dim, generator=generator).double()

    def copies(a_pos, mirrored):
        a_neg = degrade_actions(a_pos.expand(samples, k, act_dim), low, high, sigma,
                                torch.Generator().manual_seed(1))
        return torch.cat([a_neg, 2 * a_pos - a_neg]) if mirrored else a_neg

    def expected_gradient(a_pos, a_neg, lam):
        at = mean.clone().requires_grad_(True)
        shape = a_neg.shape
        loss = preforl_loss(log_prob(at.expand(shape), None, a_pos.expand(shape)),
                            log_prob(at.expand(shape), None, a_neg), alpha=alpha, gamma=1.0,
                            lam=lam)
        return torch.autograd.grad(loss, at)[0]

    def stein(a_neg, lam):
        residual, eps = a_pos - mean, a_neg - a_pos
        s_pos = -alpha * (residual ** 2).sum()
        s_neg = -alpha * ((residual + eps) ** 2).sum((-2, -1))
        f = torch.sigmoid(lam * s_neg - s_pos)[:, None, None]
        return -2 * alpha * ((1 - lam) * f.mean() * residual
                             + 2 * lam ** 2 * alpha * noise_std ** 2
                             * (f * (1 - f) * (residual + eps)).mean(0))

    def along_bc(gradient, a_pos):
        """(c, the share of the gradient not along a⁺ - μ)."""
        residual = a_pos - mean
        c = -float((gradient * residual).sum() / (residual * residual).sum())
        return c, float((gradient + c * residual).norm() / gradient.norm())

    a_neg = copies(a_pos, mirrored=True)
    pull = {}
    for lam in (0.25, 0.5, 1.0):
        gradient = expected_gradient(a_pos, a_neg, lam)
        assert (gradient - stein(a_neg, lam)).norm() < 0.02 * gradient.norm()
        pull[lam], off_axis = along_bc(gradient, a_pos)
        assert pull[lam] > 0 and off_axis < 0.02, (lam, pull[lam], off_axis)
    # f (1 - f) <= 1/4: at λ = 1 the pull is about α² s², under a fiftieth of λ = 0.5's here
    assert pull[1.0] < 2 * alpha ** 2 * noise_std ** 2 and pull[1.0] < 0.02 * pull[0.5]

    a_at_bound = a_pos.clone()
    a_at_bound[:, 0] = 1.0
    _, off_axis = along_bc(expected_gradient(a_at_bound, copies(a_at_bound, mirrored=False), 1.0),
                           a_at_bound)
    assert off_axis > 0.1
