"""Bad input: one clear line naming the problem and the fix, exit status 2, no traceback."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from preforl import suites
from preforl.__main__ import main
from preforl.data.trajectories import Episode, TrajectoryDataset

TRAIN = ["train", "--suite", "metaworld", "--task", "door-open", "--profile", "quick"]


def fails(argv, capsys, *fragments):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


def test_unknown_suite_lists_valid_ones(capsys):
    fails(["train", "--suite", "atari", "--task", "pong"], capsys, "unknown suite 'atari'",
          "metaworld")


def test_unknown_task_lists_valid_ones(capsys):
    fails(["train", "--suite", "metaworld", "--task", "dance"], capsys, "unknown task 'dance'",
          "door-open", "hammer")


@pytest.mark.parametrize("assignment, fragment", [
    ("sigma=0", "sigma must be > 0"), ("sigma=-0.1", "sigma must be > 0"),
    ("lam=0", "lam must be in (0, 1]"), ("lam=1.5", "lam must be in (0, 1]"),
    ("k=0", "k must be >= 1"), ("window=50", "window must be >= k"),
    ("batch_size=0", "batch_size must be >= 1"), ("ratio=2.5", "ratio must be"),
    ("policy=laplace", "policy must be one of"), ("k=abc", "not a valid int"),
    ("obs=rgb", "obs must be one of state, image, got 'rgb'"),
    ("encoder=vit", "encoder must be one of conv, resnet50, got 'vit'"),
    ("pretrained=maybe", "pretrained='maybe' is not a valid bool"),
    ("eval_episodes=20000", "eval_episodes must be in [0, 10000], got 20000"),
    ("seed=3", "seed is set by --seed, not --set"), ("algo=bc", "algo is set by --algo, not --set"),
])
def test_bad_hyperparameters(capsys, assignment, fragment):
    fails([*TRAIN, "--set", assignment], capsys, fragment)


def test_images_on_a_suite_without_them_name_the_suites_with_images(capsys):
    fails(["train", "--suite", "maze2d", "--task", "umaze", "--set", "obs=image"], capsys,
          "suite maze2d has state observations only; obs=image is available for: metaworld")


def test_the_image_setting_takes_the_image_profiles_values():
    from preforl.catalog import get_spec

    spec = get_spec("metaworld")
    assert spec.profile_values("quick", "image")["encoder"] == "conv"
    assert "encoder" not in spec.profile_values("quick", "state")
    config = suites.get_suite("metaworld").config("quick", obs="image")
    assert (config.obs, config.batch_size, config.steps) == ("image", 16, 2000)


def test_negative_seed_is_refused():
    from preforl.config import TrainConfig
    from preforl.errors import ConfigError

    with pytest.raises(ConfigError, match="seed must be >= 0, got -1"):
        TrainConfig(seed=-1)


@pytest.mark.parametrize("argv, option, fragment", [
    ([*TRAIN, "--seed", "-1"], "--seed", "must be >= 0, got -1"),
    ([*TRAIN, "--threads", "0"], "--threads", "must be >= 1, got 0"),
    ([*TRAIN, "--threads", "two"], "--threads", "must be a whole number, got 'two'"),
    (["collect", "--suite", "maze2d", "--task", "umaze", "--episodes", "0"], "--episodes",
     "must be >= 1, got 0"),
    (["evaluate", "--run", "runs/x", "--episodes", "-2"], "--episodes", "must be >= 1"),
])
def test_bad_counts_are_refused_by_the_parser(argv, option, fragment, capsys):
    """The message is the project's (argparse only puts the option before it)."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and option in err and fragment in err


def test_unknown_set_name_lists_valid_names(capsys):
    fails([*TRAIN, "--set", "sigmaa=0.1"], capsys, "unknown hyperparameter sigmaa", "sigma",
          "lam", "ratio")


def test_unwritable_output_directory(capsys, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    if os.access(locked, os.W_OK):  # root ignores permissions: use a path under a file
        blocker = tmp_path / "file"
        blocker.write_text("")
        out = blocker / "run"
    else:
        out = locked / "run"
    fails([*TRAIN, "--out", str(out)], capsys, "cannot write to output directory", "--out")


def _suite_with_data(monkeypatch, episodes):
    dataset = lambda task, seed: TrajectoryDataset.from_episodes(  # noqa: E731
        episodes, -np.ones(2), np.ones(2), "test/bad-v0")
    patched = dataclasses.replace(suites.get_suite("metaworld"), load_dataset=dataset, collect=None)
    monkeypatch.setitem(suites.LOADED, "metaworld", patched)


def test_dataset_without_successful_trajectory(capsys, monkeypatch, tmp_path):
    episode = Episode(np.zeros((5, 3)), np.zeros((5, 2)), np.zeros(5), success=False)
    _suite_with_data(monkeypatch, [episode, episode])
    fails([*TRAIN, "--out", str(tmp_path / "run")], capsys, "no successful trajectory", "D+")


@pytest.mark.parametrize("field", ["observations", "actions"])
def test_nan_or_inf_in_data(capsys, monkeypatch, tmp_path, field):
    values = {"observations": np.zeros((5, 3)), "actions": np.zeros((5, 2))}
    values[field][2, 1] = np.nan if field == "observations" else np.inf
    _suite_with_data(monkeypatch, [Episode(values["observations"], values["actions"],
                                           np.zeros(5), success=True)])
    fails([*TRAIN, "--out", str(tmp_path / "run")], capsys, f"NaN/inf values in {field}",
          "step 2")


def test_command_line_exit_has_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "preforl", *TRAIN, "--set", "lam=2"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "lam must be in (0, 1]" in proc.stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_missing_gpu_fails_before_any_data_is_made(capsys, monkeypatch, tmp_path):
    def no_data(task, seed):
        raise AssertionError("a dataset was loaded")

    patched = dataclasses.replace(suites.get_suite("metaworld"), load_dataset=no_data, collect=None)
    monkeypatch.setitem(suites.LOADED, "metaworld", patched)
    fails([*TRAIN, "--device", "cuda", "--out", str(tmp_path / "run")], capsys,
          "--device cuda: torch sees no CUDA GPU", "--device cpu")
    assert not (tmp_path / "run").exists()
    fails(["evaluate", "--run", str(tmp_path / "run"), "--device", "cuda"], capsys,
          "--device cuda: torch sees no CUDA GPU")


@pytest.mark.parametrize("name", ["gpu0", "mps", "meta"])
def test_unknown_device_name(name, capsys, tmp_path):
    fails([*TRAIN, "--device", name, "--out", str(tmp_path / "run")], capsys,
          f"--device {name}: not a device this tool runs on", "auto, cpu, cuda or cuda:N")


def test_gpu_index_past_the_gpus_here(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    fails([*TRAIN, "--device", "cuda:2", "--out", str(tmp_path / "run")], capsys,
          "--device cuda:2: torch sees 2 CUDA GPU(s), cuda:0 to cuda:1")


def test_a_run_directory_whose_checkpoint_holds_code_is_refused(capsys, monkeypatch, tmp_path):
    """Resuming or evaluating a run directory from elsewhere never unpickles its objects."""
    episode = Episode(np.zeros((5, 3)), np.zeros((5, 2)), np.zeros(5), success=True)
    _suite_with_data(monkeypatch, [episode, episode])
    run = tmp_path / "run"
    assert main([*TRAIN, "--out", str(run), "--set", "steps=2", "--set", "eval_episodes=0",
                 "--no-progress"]) == 0
    capsys.readouterr()
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["rng"]["numpy"] = np.random.get_state()  # an ndarray: pickled, as before 2026-12-15
    torch.save(state, run / "checkpoint.pt")
    message = "holds pickled Python objects"
    fails(["evaluate", "--run", str(run)], capsys, message, "delete it")
    (run / "result.json").unlink()  # unfinished: train resumes from the checkpoint
    fails([*TRAIN, "--out", str(run), "--set", "steps=4", "--set", "eval_episodes=0"], capsys,
          message, str(run / "checkpoint.pt"))


def test_several_pairs_follow_one_set(capsys):
    fails([*TRAIN, "--set", "steps=5", "lam=2"], capsys, "lam must be in (0, 1]")
