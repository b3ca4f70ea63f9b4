"""Image encoders: ResNet-50's torchvision layout and numerics, the weight lookup, and image
training on synthetic frames (one encoding per positive frame, bf16, resume)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from preforl import resnet
from preforl.config import TrainConfig
from preforl.encoders import build_encoder
from preforl.errors import ConfigError, DatasetError, PreforlError, SuiteError
from preforl.loss import preforl_loss
from preforl.policy import log_prob
from preforl.suites import get_suite
from preforl.trainer import Trainer, read_checkpoint
from tests.conftest import make_toy_dataset

TORCHVISION_RESNET50_PARAMETERS = 25_557_032  # torchvision.models.resnet50(), fc included
IMAGE = dict(obs="image", hidden=(32,), batch_size=3, k=4, window=8, eval_episodes=0,
             pretrained=False, log_every=1)


def image_dataset(size=84, **toy):
    """The toy dataset with a random uint8 frame per step (the state vectors stay)."""
    data = make_toy_dataset(length=12, **toy)
    frames = np.random.default_rng(0).integers(0, 256, (len(data.actions), size, size, 3))
    return dataclasses.replace(data, images=torch.from_numpy(frames.astype(np.uint8)))


@pytest.fixture(autouse=True)
def no_weights(tmp_path, monkeypatch):
    """No ImageNet weights anywhere: an empty torch cache and no explicit path."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.delenv(resnet.WEIGHTS_ENV, raising=False)


def test_resnet50_has_torchvisions_names_and_shapes():
    state = resnet.ResNet50().state_dict()
    params = sum(p.numel() for p in resnet.ResNet50().parameters())
    assert params + 2048 * 1000 + 1000 == TORCHVISION_RESNET50_PARAMETERS  # + fc
    # 53 convolutions, 53 batch norms (weight, bias, running_mean, running_var,
    # num_batches_tracked): torchvision's 320 entries less fc.weight and fc.bias.
    assert len(state) == 318
    blocks = {1: 3, 2: 4, 3: 6, 4: 3}
    names = {"conv1.weight"} | {f"bn1.{n}" for n in
                                 ("weight", "bias", "running_mean", "running_var",
                                  "num_batches_tracked")}
    for stage, count in blocks.items():
        for block in range(count):
            prefix = f"layer{stage}.{block}."
            names |= {f"{prefix}conv{i}.weight" for i in (1, 2, 3)}
            names |= {f"{prefix}bn{i}.{n}" for i in (1, 2, 3) for n in
                      ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")}
        names |= {f"layer{stage}.0.downsample.0.weight"} | {
            f"layer{stage}.0.downsample.1.{n}" for n in
            ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")}
    assert set(state) == names
    shapes = {"conv1.weight": (64, 3, 7, 7), "layer1.0.conv1.weight": (64, 64, 1, 1),
              "layer1.0.downsample.0.weight": (256, 64, 1, 1),
              "layer2.0.conv2.weight": (128, 128, 3, 3), "layer3.5.conv3.weight": (1024, 256, 1, 1),
              "layer4.0.downsample.0.weight": (2048, 1024, 1, 1),
              "layer4.2.bn3.running_var": (2048,), "layer4.2.bn3.num_batches_tracked": ()}
    for name, shape in shapes.items():
        assert tuple(state[name].shape) == shape, name


def _conv_reference(x, w, stride, padding):
    """float64 convolution by summing shifted slices (NCHW, OIHW), no torch involved."""
    n, c, h, width = x.shape
    out_c, _, kh, kw = w.shape
    x = np.pad(x, ((0, 0), (0, 0), (padding, padding), (padding, padding)))
    oh, ow = (h + 2 * padding - kh) // stride + 1, (width + 2 * padding - kw) // stride + 1
    out = np.zeros((n, out_c, oh, ow))
    for i in range(kh):
        for j in range(kw):
            patch = x[:, :, i:i + stride * oh:stride, j:j + stride * ow:stride]
            out += np.einsum("nchw,oc->nohw", patch, w[:, :, i, j])
    return out


def _bn_reference(x, bn):
    to = lambda t: t.detach().double().numpy()[None, :, None, None]  # noqa: E731
    return (x - to(bn.running_mean)) / np.sqrt(to(bn.running_var) + bn.eps) * to(bn.weight) + to(
        bn.bias)


def test_bottleneck_matches_a_float64_reference():
    torch.manual_seed(0)
    block = resnet.Bottleneck(256, 128, stride=2)
    for bn in (m for m in block.modules() if isinstance(m, torch.nn.BatchNorm2d)):
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.2, 0.2)
    block.eval().double()
    x = torch.randn(2, 256, 11, 11, dtype=torch.float64)
    relu = lambda v: np.maximum(v, 0)  # noqa: E731
    w = lambda conv: conv.weight.detach().numpy()  # noqa: E731
    xs = x.numpy()
    out = relu(_bn_reference(_conv_reference(xs, w(block.conv1), 1, 0), block.bn1))
    out = relu(_bn_reference(_conv_reference(out, w(block.conv2), 2, 1), block.bn2))
    out = _bn_reference(_conv_reference(out, w(block.conv3), 1, 0), block.bn3)
    shortcut = _bn_reference(_conv_reference(xs, w(block.downsample[0]), 2, 0),
                             block.downsample[1])
    expected = relu(out + shortcut)
    with torch.no_grad():
        got = block(x).numpy()
    assert got.shape == (2, 512, 6, 6)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10)


def test_resnet_encoder_takes_84x84_frames():
    encoder = build_encoder("resnet50", 84).eval()
    frames = torch.randint(0, 256, (2, 3, 84, 84, 3), dtype=torch.uint8)
    with torch.no_grad():
        features = encoder(frames)
    assert features.shape == (2, 3, 2048) and torch.isfinite(features).all()
    # ImageNet normalisation in the model: a frame of the channel means gives zeros at the input.
    mean = torch.tensor([0.485, 0.456, 0.406]) * 255
    x = (mean.view(1, 3, 1, 1) - encoder.pixel_mean) / encoder.pixel_std
    assert torch.allclose(x, torch.zeros(1, 3, 1, 1), atol=1e-6)


def test_imagenet_weights_load_strictly_from_the_torch_cache_or_the_explicit_path(tmp_path,
                                                                                monkeypatch):
    source = resnet.ResNet50()
    published = {**source.state_dict(), "fc.weight": torch.zeros(1000, 2048),
                 "fc.bias": torch.zeros(1000)}  # the file's layout: the trunk plus fc
    cache = tmp_path / "torch" / "hub" / "checkpoints" / resnet.WEIGHTS_FILE
    cache.parent.mkdir(parents=True)
    torch.save(published, cache)
    model = resnet.ResNet50()
    assert resnet.load_imagenet_weights(model) == cache
    for name, value in source.state_dict().items():
        assert torch.equal(model.state_dict()[name], value), name

    explicit = tmp_path / "elsewhere.pth"
    torch.save({**published, "conv1.weight": torch.ones(64, 3, 7, 7)}, explicit)
    monkeypatch.setenv(resnet.WEIGHTS_ENV, str(explicit))
    assert resnet.load_imagenet_weights(model) == explicit
    assert torch.equal(model.conv1.weight, torch.ones(64, 3, 7, 7))

    torch.save({"conv1.weight": torch.ones(64, 3, 7, 7)}, explicit)  # not a ResNet-50: strict
    with pytest.raises(RuntimeError, match="Missing key"):
        resnet.load_imagenet_weights(model)


def test_missing_weights_name_the_file_the_url_and_the_opt_out(tmp_path):
    config = TrainConfig(**{**IMAGE, "encoder": "resnet50", "pretrained": True})
    with pytest.raises(PreforlError) as err:
        Trainer.create(config, image_dataset(), device="cpu")
    message = str(err.value)
    for fragment in (str(tmp_path / "torch" / "hub" / "checkpoints" / "resnet50-11ad3fa6.pth"),
                     "https://download.pytorch.org/models/resnet50-11ad3fa6.pth",
                     "PREFORL_RESNET50_WEIGHTS", "pretrained=false"):
        assert fragment in message


@pytest.mark.parametrize("encoder", ["conv", "resnet50"])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_image_policy_trains_its_encoder(encoder, precision):
    small = dict(batch_size=2, k=2) if encoder == "resnet50" else {}  # 4 frames: CPU time
    config = TrainConfig(**{**IMAGE, **small}, encoder=encoder, precision=precision)
    trainer = Trainer.create(config, image_dataset(), device="cpu")
    before = {name: p.detach().clone() for name, p in trainer.policy.encoder.named_parameters()}
    assert all(p.requires_grad for p in trainer.policy.encoder.parameters())  # not frozen
    metrics = [trainer.train_step() for _ in range(2 if encoder == "conv" else 1)]
    assert all(torch.isfinite(v) for m in metrics for v in m.values())
    changed = [name for name, p in trainer.policy.encoder.named_parameters()
               if not torch.equal(p, before[name])]
    assert len(changed) == len(before)


def test_each_positive_frame_is_encoded_once_per_step():
    trainer = Trainer.create(TrainConfig(**IMAGE, operators="action+state"), image_dataset(),
                      device="cpu")
    seen = []
    trainer.policy.encoder.trunk.register_forward_hook(lambda m, i, o: seen.append(i[0].shape))
    batch = trainer.sampler.sample(torch.Generator().manual_seed(0),
                                   torch.Generator().manual_seed(1))
    assert batch.neg_actions.shape[1] == 2  # two negatives per positive...
    trainer.train_step()
    assert seen == [torch.Size([3 * 4, 3, 84, 84])]  # ...one encoding of its B*k frames


def test_shared_encoding_matches_encoding_every_negative_separately():
    torch.manual_seed(0)
    config = TrainConfig(**IMAGE, operators="action+state", lam=0.7)
    trainer = Trainer.create(config, image_dataset(), device="cpu")
    policy = trainer.policy
    batch = trainer.sampler.sample(torch.Generator().manual_seed(0),
                                   torch.Generator().manual_seed(1))
    loss, _ = trainer.loss(batch)
    shared = torch.autograd.grad(loss, list(policy.parameters()))

    mean, _ = policy(batch.states)
    logp_pos = log_prob(mean, None, batch.actions)
    logp_neg = torch.stack([log_prob(policy(batch.states)[0], None, batch.neg_actions[:, m])
                            for m in range(batch.neg_actions.shape[1])], dim=1)
    reference = preforl_loss(logp_pos, logp_neg, alpha=config.alpha, gamma=config.gamma,
                             lam=config.lam, mask=batch.mask)
    separate = torch.autograd.grad(reference, list(policy.parameters()))
    torch.testing.assert_close(loss, reference)
    for a, b in zip(shared, separate, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def _one_step(config, data, chunk_reference=0):
    """One step's gradients and buffers; with ``chunk_reference`` the encoder's trunk encodes
    that many frames per forward pass inside one ordinary autograd graph (the reference)."""
    trainer = Trainer.create(config, data, device="cpu")
    if chunk_reference:
        trunk = trainer.policy.encoder.trunk
        whole = trunk.forward
        trunk.forward = lambda x: torch.cat([whole(part) for part in x.split(chunk_reference)])
    trainer.train_step()
    grads = {name: p.grad.clone() for name, p in trainer.policy.named_parameters()}
    return grads, {name: b.clone() for name, b in trainer.policy.named_buffers()}


def _assert_same(a, b, rtol, atol=0.0):
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=rtol, atol=atol, msg=name)


@pytest.mark.parametrize("encoder", ["conv", "resnet50"])
def test_chunked_encoding_gives_the_gradients_of_encoding_each_chunk_in_its_own_pass(encoder):
    data = image_dataset()
    config = TrainConfig(**{**IMAGE, "batch_size": 2, "k": 5}, encoder=encoder)  # 10 frames
    chunked = config.replace(encoder_chunk=4)  # chunks of 4, 4 and 2 frames
    grads, buffers = _one_step(chunked, data)
    reference_grads, reference_buffers = _one_step(config, data, chunk_reference=4)
    _assert_same(grads, reference_grads, rtol=1e-4, atol=1e-7)
    # One running-statistics update per chunk, as in the reference (resnet50's batch norms).
    _assert_same(buffers, reference_buffers, rtol=0)
    whole_grads, _ = _one_step(config, data)
    if encoder == "conv":  # no batch norm: chunks change nothing
        _assert_same(grads, whole_grads, rtol=1e-4, atol=1e-7)
    else:  # batch-norm statistics per chunk, not over the 10 frames
        assert not torch.allclose(grads["encoder.trunk.conv1.weight"],
                                  whole_grads["encoder.trunk.conv1.weight"], rtol=1e-2)


def test_chunked_encoding_bounds_each_encoder_pass_and_trains_in_bf16():
    config = TrainConfig(**IMAGE, encoder_chunk=5, precision="bf16")  # 12 frames per step
    trainer = Trainer.create(config, image_dataset(), device="cpu")
    seen = []
    trainer.policy.encoder.trunk.register_forward_hook(
        lambda m, i, o: seen.append((i[0].shape[0], torch.is_grad_enabled())))
    before = {name: p.detach().clone() for name, p in trainer.policy.named_parameters()}
    metrics = trainer.train_step()
    assert seen == [(5, False), (5, False), (2, False), (5, True), (5, True), (2, True)]
    assert all(torch.isfinite(v) for v in metrics.values())
    assert all(not torch.equal(p, before[name]) for name, p in trainer.policy.named_parameters())
    with pytest.raises(ConfigError, match="encoder_chunk must be >= 0"):
        config.replace(encoder_chunk=-1)


def test_running_out_of_memory_names_encoder_chunk(monkeypatch):
    trainer = Trainer.create(TrainConfig(**IMAGE, steps=2), image_dataset(), device="cpu")

    def out_of_memory():
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 38.00 GiB")

    monkeypatch.setattr(trainer, "train_step", out_of_memory)
    with pytest.raises(PreforlError) as error:
        trainer.fit()
    message = str(error.value)
    for fragment in ("out of cpu memory at step 1", "Tried to allocate 38.00 GiB",
                     "encoder_chunk", "12 frames", "last checkpoint"):
        assert fragment in message


def test_image_run_resumes_bit_identically(tmp_path):
    data = image_dataset()
    config = TrainConfig(**{**IMAGE, "steps": 6, "checkpoint_every": 0})
    straight = Trainer.create(config, data, device="cpu")
    straight.fit()
    first = Trainer.create(config.replace(steps=3), data, device="cpu")
    first.fit(checkpoint_path=tmp_path / "ckpt.pt")
    state = read_checkpoint(tmp_path / "ckpt.pt")
    assert state["config"]["obs"] == "image" and state["policy_init"]["encoder"] == "conv"
    resumed = Trainer.create(config, data, device="cpu")
    resumed.load(tmp_path / "ckpt.pt")
    resumed.fit()
    for (name, a), b in zip(straight.policy.state_dict().items(),
                            resumed.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    other = Trainer.create(config.replace(encoder="resnet50"), data, device="cpu")
    with pytest.raises(ValueError, match="encoder"):
        other.load(tmp_path / "ckpt.pt")


def test_image_config_round_trips_and_needs_frames():
    config = TrainConfig(**IMAGE, encoder="resnet50")
    assert TrainConfig.from_values(config.to_params()) == config
    assert TrainConfig.from_values({"obs": "image", "pretrained": "false"}).pretrained is False
    with pytest.raises(DatasetError, match="obs=image needs a dataset of rendered frames"):
        Trainer.create(TrainConfig(**IMAGE), make_toy_dataset(), device="cpu")


def test_metaworld_image_profiles_follow_table_11():
    suite = get_suite("metaworld")
    paper = suite.config("paper", obs="image")
    assert (paper.obs, paper.encoder, paper.pretrained) == ("image", "resnet50", True)
    assert (paper.k, paper.batch_size, paper.steps, paper.lr, paper.operators, paper.sigma,
            paper.hidden, paper.lam, paper.alpha, paper.gamma) == (
        100, 64, 15000, 3e-4, "action", 0.01, (1024, 1024, 1024), 0.5, 0.1, 1.0)
    assert suite.config("quick", obs="image").encoder == "conv"
    assert suite.config("paper").obs == "state"
    with pytest.raises(SuiteError, match="obs=image is available for: metaworld"):
        get_suite("adroit").config("paper", obs="image")
