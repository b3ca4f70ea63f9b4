"""BC pretraining (``bc_steps``, CPL's schedule: BC alone for the first steps, then the
contrastive loss) against a float64 reference of both losses, its checks, exact resume in and
after the BC phase; and BC on batches of single transitions (``k=1, window=1``)."""

import numpy as np
import pytest
import torch
from scipy.stats import norm

from preforl.config import TrainConfig
from preforl.errors import ConfigError
from preforl.logger import NullLogger
from preforl.trainer import Trainer
from tests.conftest import make_toy_dataset

# k=12 against 10-step short episodes: some segments are padded (masked steps)
TINY = dict(hidden=(32, 32), batch_size=8, k=12, window=20, lr=1e-3, log_every=1,
            eval_episodes=0, sigma=0.05, checkpoint_every=0)


def recording(trainer):
    """Makes ``trainer`` keep every batch it samples; returns the list they go to."""
    batches = []
    sample = trainer.sampler.sample

    def record(*args):
        batches.append(sample(*args))
        return batches[-1]

    trainer.sampler.sample = record
    return batches


def policy_outputs(weights, policy, states):
    """(μ, log σ or None) of the policy's MLP, recomputed in float64 numpy from ``weights``
    (its state dict as arrays): Linear/ReLU layers, μ = centre + half range · tanh(raw)."""
    x = states.numpy().astype(np.float64)
    for index, layer in enumerate(policy.net):
        if isinstance(layer, torch.nn.Linear):
            x = x @ weights[f"net.{index}.weight"].T + weights[f"net.{index}.bias"]
        else:
            x = np.maximum(x, 0)
    act_dim = policy.act_dim
    mean = weights["action_center"] + weights["action_half_range"] * np.tanh(x[..., :act_dim])
    return mean, (None if policy.kind == "fixed_var" else
                  np.clip(x[..., act_dim:], -5.0, 2.0))


def log_likelihood(mean, log_std, actions):
    """log π(a|s) over the action dimensions: -‖μ - a‖² (fixed_var) or the Gaussian density."""
    if log_std is None:
        return -((actions - mean) ** 2).sum(-1)
    return norm.logpdf(actions, loc=mean, scale=np.exp(log_std)).sum(-1)


def reference_losses(weights, policy, batch, config):
    """(BC loss, contrastive loss + bc_coeff x BC) of ``batch`` in float64."""
    mask = batch.mask.numpy()
    actions = batch.actions.numpy().astype(np.float64)
    mean, log_std = policy_outputs(weights, policy, batch.states)
    logp_pos = log_likelihood(mean, log_std, actions)
    bc = -(logp_pos * mask).sum() / mask.sum()
    neg_actions = batch.neg_actions.numpy().astype(np.float64)  # (B, M, k, A)
    if batch.neg_states is None:  # degraded copies, on the positive's states and steps
        logp_neg = log_likelihood(mean[:, None], None if log_std is None else log_std[:, None],
                                  neg_actions)
        neg_mask = mask[:, None]
    else:  # CPL: D- segments with their own states and steps
        neg_mean, neg_log_std = policy_outputs(weights, policy, batch.neg_states)
        logp_neg = log_likelihood(neg_mean, neg_log_std, neg_actions[:, 0])[:, None]
        neg_mask = batch.neg_mask.numpy()[:, None]
    discount = config.gamma ** np.arange(config.k)
    s_pos = (config.alpha * discount * logp_pos * mask).sum(-1)
    s_neg = (config.alpha * discount * logp_neg * neg_mask).sum(-1)
    logits = s_pos[:, None] - config.lam * s_neg
    return bc, np.logaddexp(0.0, -logits).mean() + config.bc_coeff * bc


@pytest.mark.parametrize("values", [
    dict(algo="preforl"), dict(algo="preforl", policy="gaussian", bc_coeff=0.5),
    dict(algo="cpl"), dict(algo="cpl", policy="gaussian"),
])
def test_the_first_bc_steps_minimise_bc_then_the_contrastive_loss(values):
    config = TrainConfig(steps=6, bc_steps=3, **{**TINY, **values})
    trainer = Trainer.create(config, make_toy_dataset(short_every=4), device="cpu")
    batches = recording(trainer)
    for step in range(config.steps):
        weights = {name: value.numpy().astype(np.float64)
                   for name, value in trainer.policy.state_dict().items()}
        metrics = trainer.train_step()
        bc, contrastive = reference_losses(weights, trainer.policy, batches[-1], config)
        in_bc_phase = step < config.bc_steps
        assert float(metrics["train/bc_phase"]) == float(in_bc_phase)
        expected = bc if in_bc_phase else contrastive
        assert float(metrics["train/loss"]) == pytest.approx(expected, rel=1e-5, abs=1e-6), step
        assert abs(bc - contrastive) > 1e-4 * abs(bc)  # 10x the tolerance: the phases differ
        assert float(metrics["train/bc_loss"]) == pytest.approx(bc, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("values", [dict(algo="preforl"), dict(algo="bc", bc_steps=0)])
def test_the_bc_phase_trains_exactly_as_algo_bc(values):
    """PREFORL's default negatives (↓a, fresh noise) draw what BC's diagnostic copies draw, so
    its BC phase takes BC's very steps; algo=bc ignores bc_steps (BC throughout)."""
    dataset = make_toy_dataset()
    config = TrainConfig(steps=20, bc_steps=10, **TINY)
    pretrained = Trainer.create(config.replace(**values), dataset, device="cpu")
    pretrained.fit(until=10)
    bc = Trainer.create(config.replace(algo="bc"), dataset, device="cpu")
    bc.fit(until=10)
    for (name, a), b in zip(pretrained.policy.state_dict().items(),
                            bc.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_adam_starts_afresh_at_the_switch():
    """As CPL's code rebuilds its optimizer after BC pretraining: at step bc_steps Adam's
    moments are cleared, so its step counts restart there, and the first contrastive step is
    the one a fresh Adam takes from the pretrained weights."""
    dataset = make_toy_dataset()
    config = TrainConfig(steps=14, bc_steps=10, **TINY)
    trainer = Trainer.create(config, dataset, device="cpu")
    trainer.fit(until=10)
    assert {int(s["step"]) for s in trainer.optimizer.state.values()} == {10}
    fresh = Trainer.create(config.replace(bc_steps=0), dataset, device="cpu")
    fresh.policy.load_state_dict(trainer.policy.state_dict())
    fresh.generator.set_state(trainer.generator.get_state())
    fresh.noise.set_state(trainer.noise.get_state())
    fresh.step = 10
    trainer.train_step()
    fresh.train_step()
    assert {int(s["step"]) for s in trainer.optimizer.state.values()} == {1}
    for (name, a), b in zip(trainer.policy.state_dict().items(),
                            fresh.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_bc_steps_is_checked_against_steps():
    assert TrainConfig(steps=10, bc_steps=10).bc_steps == 10  # BC for the whole run
    assert TrainConfig.from_values({"steps": "10", "bc_steps": "4"}).bc_steps == 4
    with pytest.raises(ConfigError, match=r"bc_steps must be in \[0, steps\] \(steps=10\), got 11"):
        TrainConfig(steps=10, bc_steps=11)
    with pytest.raises(ConfigError, match=r"bc_steps must be in \[0, steps\] .*got -1"):
        TrainConfig.from_values({"bc_steps": "-1"})
    with pytest.raises(ConfigError, match="bc_steps='two' is not a valid int"):
        TrainConfig.from_values({"bc_steps": "two"})


class _Metrics(NullLogger):
    def __init__(self):
        self.logged = {}

    def log_metrics(self, metrics, step):
        self.logged[step] = metrics


def test_the_logged_bc_phase_is_the_share_of_bc_steps():
    logger = _Metrics()
    config = TrainConfig(steps=30, bc_steps=15, **{**TINY, "log_every": 10})
    Trainer.create(config, make_toy_dataset(), logger=logger, device="cpu").fit()
    assert {step: m["train/bc_phase"] for step, m in logger.logged.items()} == {
        10: 1.0, 20: 0.5, 30: 0.0}


@pytest.mark.parametrize("algo", ["preforl", "cpl"])
@pytest.mark.parametrize("stop", [8, 15, 22])  # inside the BC phase, at its end, after it
def test_resume_in_and_after_the_bc_phase_is_bit_identical(tmp_path, algo, stop):
    dataset = make_toy_dataset(short_every=4)
    config = TrainConfig(algo=algo, steps=30, bc_steps=15, **TINY)
    straight = Trainer.create(config, dataset, device="cpu")
    straight.fit()

    first = Trainer.create(config, dataset, device="cpu")
    first.fit(checkpoint_path=tmp_path / "ckpt.pt", until=stop)
    torch.manual_seed(1234)  # disturb global RNGs: the checkpoint must restore them
    resumed = Trainer.create(config, dataset, device="cpu")
    resumed.load(tmp_path / "ckpt.pt")
    assert resumed.step == stop
    resumed.fit()
    for (name, a), b in zip(straight.policy.state_dict().items(),
                            resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    other = Trainer.create(config.replace(bc_steps=5), dataset, device="cpu")
    with pytest.raises(ValueError, match="bc_steps"):  # it changes what is learned
        other.load(tmp_path / "ckpt.pt")


def test_k1_window1_batches_are_single_transitions_from_across_the_dataset():
    dataset = make_toy_dataset(n_success=16, short_every=4)
    config = TrainConfig(algo="bc", steps=300, **{**TINY, "k": 1, "window": 1, "batch_size": 64})
    trainer = Trainer.create(config, dataset, device="cpu")
    segments = trainer.sampler.segments
    generator = torch.Generator().manual_seed(0)
    trajectory = torch.repeat_interleave(torch.arange(len(dataset.lengths)), dataset.lengths)
    positive_rows = set(dataset.rows(dataset.positive).tolist())
    seen_rows = set()
    for _ in range(20):
        rows, mask = segments.sample(dataset.positive, generator)
        assert rows.shape == mask.shape == (64, 1) and bool(mask.all())
        assert set(rows.flatten().tolist()) <= positive_rows
        assert len(set(trajectory[rows.flatten()].tolist())) >= 12  # not a few trajectories
        seen_rows |= set(rows.flatten().tolist())
    # every D+ trajectory, from its first step to its last
    assert set(trajectory[sorted(seen_rows)].tolist()) == set(dataset.positive.tolist())
    position = torch.tensor(sorted(seen_rows)) - dataset.starts[trajectory[sorted(seen_rows)]]
    assert {0, int(dataset.lengths.max()) - 1} <= set(position.tolist())

    batch = trainer.sampler.sample(generator, trainer.noise)
    assert batch.states.shape == (64, 1, dataset.obs_dim)
    assert batch.neg_actions.shape == (64, 1, 1, dataset.act_dim)  # BC's diagnostic ↓a copy
    history = [trainer.train_step() for _ in range(config.steps)]
    assert all(np.isfinite(float(v)) for v in history[-1].values())
    late = np.mean([float(m["train/action_mse"]) for m in history[-20:]])
    assert late < 0.2 * float(history[0]["train/action_mse"])
