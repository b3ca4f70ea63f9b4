"""The trainer on a toy problem: learning, the negatives, precision, and exact resume."""

import math

import numpy as np
import pytest
import torch

from preforl.config import TrainConfig
from preforl.errors import DatasetError, PreforlError
from preforl.trainer import Trainer
from tests.conftest import make_toy_dataset

SMALL = dict(hidden=(64, 64), batch_size=16, k=20, window=40, lr=1e-3, log_every=10,
             eval_episodes=0, sigma=0.05)


def run(dataset, steps, **values):
    trainer = Trainer.create(TrainConfig(steps=steps, **{**SMALL, **values}), dataset, device="cpu")
    first = trainer.train_step()
    history = [first]
    while trainer.step < steps:
        history.append(trainer.train_step())
    return trainer, history


def mean_of(history, name, last=20):
    return sum(float(m[name]) for m in history[-last:]) / min(last, len(history))


@pytest.mark.parametrize("policy", ["fixed_var", "gaussian"])
def test_preforl_preferred_segment_accuracy_rises(toy_dataset, policy):
    trainer, history = run(toy_dataset, 400, policy=policy)
    assert float(history[0]["train/accuracy"]) < 0.5
    assert mean_of(history, "train/accuracy") > 0.9
    assert mean_of(history, "train/action_mse") < 0.5 * float(history[0]["train/action_mse"])
    assert all(math.isfinite(float(v)) for v in history[-1].values())


@pytest.mark.parametrize("policy", ["fixed_var", "gaussian"])
def test_bc_fits_the_demonstrations(toy_dataset, policy):
    trainer, history = run(toy_dataset, 600, algo="bc", policy=policy)
    assert mean_of(history, "train/action_mse") < 0.01
    obs = toy_dataset.observations[toy_dataset.rows(toy_dataset.positive)]
    act = toy_dataset.actions[toy_dataset.rows(toy_dataset.positive)]
    with torch.no_grad():
        assert ((trainer.policy.act(obs) - act) ** 2).mean() < 0.01


def test_cpl_contrasts_failures_and_needs_them(toy_dataset):
    _, history = run(toy_dataset, 200, algo="cpl")
    assert mean_of(history, "train/accuracy") > 0.9
    only_success = make_toy_dataset(n_failure=0)
    with pytest.raises(DatasetError, match="no.*failed|none"):
        Trainer.create(TrainConfig(algo="cpl", **SMALL), only_success, device="cpu")


def test_one_network_pass_serves_every_negative(toy_dataset):
    trainer = Trainer.create(TrainConfig(operators="action+state", **SMALL), toy_dataset, device="cpu")
    seen = []
    trainer.policy.net.register_forward_hook(lambda m, i, o: seen.append(i[0].shape))
    trainer.train_step()
    assert seen == [torch.Size([16, 20, toy_dataset.obs_dim])]


def test_state_negatives_come_from_the_neighbour_table(toy_dataset):
    trainer = Trainer.create(TrainConfig(operators="state", **SMALL), toy_dataset, device="cpu")
    sampler = trainer.sampler
    negatives = sampler.negatives
    batch = sampler.sample(torch.Generator().manual_seed(0), torch.Generator().manual_seed(1))
    assert batch.neg_actions.shape == (16, 1, 20, toy_dataset.act_dim)
    # Failures act at random, so most expert states find a lower-reward neighbour.
    assert negatives.state_found.float().mean() > 0.5
    pool_actions = toy_dataset.actions[toy_dataset.rows(toy_dataset.negative)]
    found = negatives.state_found[negatives.slot[torch.arange(len(toy_dataset.actions))]
                                .clamp(min=0)]
    assert found.any()
    flat = batch.neg_actions[:, 0].reshape(-1, toy_dataset.act_dim)
    is_pool_action = (flat[:, None, :] == pool_actions[None]).all(-1).any(-1)
    assert is_pool_action.float().mean() > 0.3  # the found ones are D- actions


def test_finite_ratio_reuses_a_fixed_set_of_copies(toy_dataset):
    trainer = Trainer.create(TrainConfig(ratio=1, **SMALL), toy_dataset, device="cpu")
    g = torch.Generator().manual_seed(0)
    a = trainer.sampler.sample(g, torch.Generator().manual_seed(1))
    b = trainer.sampler.sample(torch.Generator().manual_seed(0), torch.Generator().manual_seed(2))
    assert torch.equal(a.neg_actions, b.neg_actions)  # same rows -> the same single copy
    fresh = Trainer.create(TrainConfig(ratio=math.inf, **SMALL), toy_dataset, device="cpu").sampler
    c = fresh.sample(torch.Generator().manual_seed(0), torch.Generator().manual_seed(1))
    d = fresh.sample(torch.Generator().manual_seed(0), torch.Generator().manual_seed(2))
    assert torch.equal(c.actions, d.actions) and not torch.equal(c.neg_actions, d.neg_actions)


def test_bf16_trains(toy_dataset):
    _, history = run(toy_dataset, 200, precision="bf16")
    assert mean_of(history, "train/accuracy") > 0.8


@pytest.mark.parametrize("values", [
    dict(), dict(ratio=5, operators="action+state", policy="gaussian"), dict(algo="cpl"),
    dict(algo="bc", bc_coeff=0.0), dict(bc_coeff=0.5),
])
def test_resume_is_bit_identical(tmp_path, values):
    dataset = make_toy_dataset(short_every=4)
    config = TrainConfig(steps=30, checkpoint_every=0, **{**SMALL, **values})
    straight = Trainer.create(config, dataset, device="cpu")
    straight.fit()

    first = Trainer.create(config.replace(steps=12), dataset, device="cpu")
    first.fit(checkpoint_path=tmp_path / "ckpt.pt")
    torch.manual_seed(1234)  # disturb global RNGs: the checkpoint must restore them
    resumed = Trainer.create(config, dataset, device="cpu")
    resumed.load(tmp_path / "ckpt.pt")
    assert resumed.step == 12
    resumed.fit()
    for (name, a), b in zip(straight.policy.state_dict().items(),
                            resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    for a, b in zip(straight.optimizer.state_dict()["state"].values(),
                    resumed.optimizer.state_dict()["state"].values(), strict=True):
        assert torch.equal(a["exp_avg"], b["exp_avg"])


def test_checkpoint_from_other_hyperparameters_is_refused(tmp_path, toy_dataset):
    trainer = Trainer.create(TrainConfig(steps=2, **SMALL), toy_dataset, device="cpu")
    trainer.fit(checkpoint_path=tmp_path / "ckpt.pt")
    other = Trainer.create(TrainConfig(steps=2, **{**SMALL, "lam": 1.0}), toy_dataset, device="cpu")
    with pytest.raises(ValueError, match="lam"):
        other.load(tmp_path / "ckpt.pt")


class _WritesAFile:
    """Unpickling it runs code: it creates the file its path names."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_checkpoints_hold_data_only(tmp_path, toy_dataset):
    trainer = Trainer.create(TrainConfig(steps=2, **SMALL), toy_dataset, device="cpu")
    trainer.fit(checkpoint_path=tmp_path / "ckpt.pt")
    state = torch.load(tmp_path / "ckpt.pt", weights_only=True)  # no pickled objects
    assert state["step"] == 2 and isinstance(state["rng"]["numpy"]["key"], torch.Tensor)


@pytest.mark.parametrize("extra", ["code", "numpy-state"])
def test_a_checkpoint_with_pickled_objects_is_refused(tmp_path, toy_dataset, extra):
    trainer = Trainer.create(TrainConfig(steps=2, **SMALL), toy_dataset, device="cpu")
    state = trainer.state_dict()
    marker = tmp_path / "code-ran"
    if extra == "code":
        state["payload"] = _WritesAFile(marker)
    else:  # how checkpoints were written before 2026-12-15: numpy's state as an ndarray
        state["rng"]["numpy"] = np.random.get_state()
    torch.save(state, tmp_path / "ckpt.pt")
    with pytest.raises(PreforlError, match=r"checkpoint .*ckpt\.pt holds pickled Python objects"
                                           r".*delete it to start the run from step 0"):
        trainer.load(tmp_path / "ckpt.pt")
    assert not marker.exists()
