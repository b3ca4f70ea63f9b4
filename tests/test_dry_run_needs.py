"""A dry run plans and estimates without what only the trials need, and says what they will
need: the ResNet-50 ImageNet weights (its probes start from random weights) and the published
datasets not on disk. A weights file that is not a checkpoint is one line at every command."""

import pytest
import torch

from preforl import resnet
from preforl.errors import PreforlError
from sweeps import estimate
from sweeps.run import main
from tests.test_image_encoders import image_dataset

# a ResNet-50 image sweep of one trial at sizes a CPU probes in seconds
IMAGES = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick", "--algos",
          "bc", "--seeds", "1", "--set", "obs=image", "--set", "encoder=resnet50", "--set",
          "batch_size=2", "--set", "k=2", "--set", "window=4", "--set", "steps=10", "--set",
          "eval_every=10", "--eval-episodes", "1", "--dry-run"]


@pytest.fixture
def weights(tmp_path, monkeypatch):
    """Where the weights are looked for (none there yet), and a cache of its own."""
    path = tmp_path / "torch" / resnet.WEIGHTS_FILE
    monkeypatch.setenv(resnet.WEIGHTS_ENV, str(path))
    monkeypatch.setenv("PREFORL_CACHE", str(tmp_path / "cache"))
    return path


@pytest.fixture
def known(monkeypatch):
    """Every trial kind calibrated already: no probe."""
    monkeypatch.setattr(estimate, "calibrate",
                        lambda *args: estimate.Calibration(0.01, 1.0, 0.0, "observed"))


def test_a_dry_run_needs_no_weights_and_says_the_trials_do(weights, capsys):
    """The probe itself runs (random weights cost the same), and the plan is printed."""
    assert main(IMAGES) == 0
    captured = capsys.readouterr()
    assert "metaworld-button-press-bc-seed0" in captured.out and "1 probed now" in captured.out
    (line,) = captured.err.splitlines()
    assert line.startswith("warning: the trials will need ImageNet's ResNet-50 weights (this "
                           f"plan's probes used random ones): ResNet-50 ImageNet weights not "
                           f"found at {weights}: download {resnet.WEIGHTS_URL} to that path")
    assert not weights.exists()


@pytest.mark.parametrize("written", ["truncated", "empty", "a page"])
def test_a_weights_file_that_is_not_a_checkpoint_is_one_line_at_every_command(
        weights, written, tmp_path, capsys, monkeypatch, known):
    from preforl import __main__ as cli
    from preforl import run

    weights.parent.mkdir(parents=True)
    if written == "truncated":  # an interrupted download
        torch.save(resnet.ResNet50().state_dict(), weights)
        weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 3])
    else:
        weights.write_text("" if written == "empty" else "<html>503 Service Unavailable</html>")
    with pytest.raises(PreforlError) as error:
        resnet.load_imagenet_weights(resnet.ResNet50())
    message = str(error.value)
    assert "\n" not in message and message.startswith(f"{weights} (")
    assert "is not a checkpoint" in message and "an interrupted download? Delete it and " \
        f"download {resnet.WEIGHTS_URL} to that path" in message

    # a run: exit 2 and the message, no traceback
    monkeypatch.setattr(run, "load_dataset", lambda *args, **kwargs: image_dataset())
    assert cli.main(["train", "--suite", "metaworld", "--task", "button-press", "--profile",
                     "quick", "--set", "obs=image", "--set", "encoder=resnet50", "--out",
                     str(tmp_path / "out"), "--no-progress"]) == 2
    assert capsys.readouterr().err == f"error: {message}\n"
    # a dry run: its plan, and the message as a warning
    assert main(IMAGES) == 0
    assert capsys.readouterr().err == (f"warning: the trials will need ImageNet's ResNet-50 "
                                       f"weights (this plan's probes used random ones): "
                                       f"{message}\n")


def test_the_dry_run_names_the_published_datasets_not_on_disk(root, capsys, known):
    """As the real run stops with them (sweeps/preflight.py check_datasets), but as a warning
    after the plan: 12 datasets, one per Adroit task, none in the empty datasets folder."""
    from preforl.suites import get_suite

    assert main(["--suite", "adroit", "--dry-run"]) == 0
    captured = capsys.readouterr()
    assert "adroit-none-paper: 120 trials" in captured.out
    (line,) = captured.err.splitlines()
    assert line.startswith("warning: 12 Minari dataset(s) of this sweep are not on disk")
    for task in get_suite("adroit").tasks:
        (dataset,) = get_suite("adroit").published_ids(task)
        assert f"minari download {dataset}" in line
    assert str(root) in line


def test_an_image_probe_trains_on_few_segments_and_scales_its_step_to_the_trials_batch(
        weights, monkeypatch):
    """The paper's image step (64 segments of 100 frames: about 20 GB on a CPU) is probed on
    one segment (at most 128 frames), its time multiplied by 64; a state probe keeps its batch."""
    from preforl.suites import get_suite
    from preforl.trainer import Trainer

    suite = get_suite("metaworld")
    batches = []
    create = Trainer.create

    def recording_create(config, *args, **kwargs):
        batches.append(config.batch_size)
        return create(config.replace(encoder="conv", k=2, window=4, hidden=(8,)), *args,
                      **kwargs)

    monkeypatch.setattr(Trainer, "create", recording_create)
    monkeypatch.setattr(estimate, "_time", lambda step, **kw: 0.5)  # a step timed at 0.5 s
    paper = suite.config("paper", obs="image")
    assert (paper.batch_size, paper.k, paper.encoder) == (64, 100, "resnet50")
    assert estimate.probe_segments(paper) == 1
    probe = estimate.calibrate(suite.for_obs("image"), "button-press", paper, 1)
    assert batches == [1] and probe.step_seconds == pytest.approx(0.5 * 64)
    state = suite.config("paper")
    assert estimate.probe_segments(state) == 64
    assert estimate.probe_segments(paper.replace(k=10)) == 12  # 128 // 10 frames' segments
