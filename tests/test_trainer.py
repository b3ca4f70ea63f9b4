"""The trainer on a toy problem: learning, the negatives, precision, and exact resume."""

import json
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


@pytest.mark.parametrize("kernels, expected", [(True, "bf16"), (False, "fp32")])
def test_auto_precision_is_bf16_only_where_the_cpu_has_bf16_kernels(toy_dataset, monkeypatch,
                                                                    kernels, expected):
    """A CPU without bf16 matmul kernels (AVX2 only) emulates bf16 about 37x slower than fp32:
    ``auto`` (the quick profiles') trains and evaluates in fp32 there, bf16 elsewhere, and the
    trainer's config says which; an explicit precision is kept as asked."""
    import preforl.inference as inference

    monkeypatch.setattr(inference, "bf16_kernels_available", lambda: kernels)
    assert inference.resolve_precision("auto", "cpu") == expected
    assert inference.resolve_precision("fp32", "cpu") == "fp32"
    assert inference.resolve_precision("bf16", "cpu") == "bf16"
    config = TrainConfig(algo="bc", hidden=(16,), batch_size=4, k=8, window=16, steps=2,
                         precision="auto")
    trainer = Trainer.create(config, toy_dataset, device="cpu")
    assert trainer.config.precision == expected and config.precision == "auto"
    assert isinstance(trainer._autocast(), torch.autocast) == (expected == "bf16")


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


class _Killed(BaseException):
    """Stands for the SIGKILL that stops a process in the middle of a checkpoint write."""


def _killed(*args, **kwargs):
    raise _Killed


@pytest.mark.parametrize("cut", ["while writing the tmp file", "before the rename"])
def test_a_checkpoint_write_cut_short_leaves_the_previous_checkpoint(tmp_path, toy_dataset,
                                                                     monkeypatch, cut):
    import preforl.trainer as trainer_module

    config = TrainConfig(steps=20, **SMALL)
    trainer = Trainer.create(config, toy_dataset, device="cpu")
    path = tmp_path / "checkpoint.pt"
    trainer.fit(until=10)
    trainer.save(path)
    before = path.read_bytes()
    trainer.fit()
    if cut == "before the rename":
        monkeypatch.setattr(trainer_module, "os", type("os", (), {"replace": _killed}))
    else:
        save = torch.save

        def half_written(obj, file):
            save(obj, file)
            with open(file, "r+b") as f:
                f.truncate(len(before) // 2)
            raise _Killed

        monkeypatch.setattr(torch, "save", half_written)
    with pytest.raises(_Killed):
        trainer.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before and (tmp_path / "checkpoint.pt.tmp").exists()
    resumed = Trainer.create(config, toy_dataset, device="cpu")
    resumed.load(path)  # the previous checkpoint, whole
    assert resumed.step == 10
    trainer.save(path)  # the next write goes through the leftover tmp file
    resumed.load(path)
    assert resumed.step == 20 and not (tmp_path / "checkpoint.pt.tmp").exists()


def test_a_resumed_metrics_file_drops_a_line_cut_short(tmp_path):
    from preforl.logger import JsonlLogger

    path = tmp_path / "metrics.jsonl"
    logger = JsonlLogger(path)
    for step in (5, 10, 15):
        logger.log_metrics({"train/loss": 1.0 / step}, step)
    logger.close()
    with open(path, "a") as file:  # killed in the middle of a line
        file.write('{"step": 20, "train/lo')
    resumed = JsonlLogger(path, resume_from=10)
    resumed.log_metrics({"train/loss": 0.5}, 15)
    resumed.close()
    assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [5, 10, 15]
    assert not path.with_name("metrics.jsonl.tmp").exists()
