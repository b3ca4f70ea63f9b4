"""Image-based MetaWorld on real offscreen renders: frames, the image dataset, training end to
end with the small encoder, vectorised evaluation, and a clean EGL shutdown."""

from __future__ import annotations

import functools
import json
import subprocess
import sys

import minari
import numpy as np
import pytest
import torch

from preforl import run
from preforl.data import metaworld as mw
from preforl.data import minari_store as store
from preforl.suites import get_suite
from tests.conftest import assert_matches_one_env_loop

pytestmark = pytest.mark.filterwarnings("ignore:Constant.*too high")  # metaworld policies
TASK = "button-press"  # ~60 scripted steps to success: ~10 s of rendering per demo


@pytest.fixture(scope="module")
def image_data(tmp_path_factory):
    """One scripted demo (stopped at first success) rendered into a temp datasets root."""
    with pytest.MonkeyPatch.context() as patch:
        root = tmp_path_factory.mktemp("datasets")
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        did = mw.collect(TASK, 1, hold_steps=0, obs="image", progress=False)
        yield did, mw.load(TASK, 1, hold_steps=0, obs="image"), root


def test_frames_have_the_right_shape_and_follow_the_state():
    env = mw.make_env(TASK, obs="image")
    try:
        first, _ = env.reset(seed=5)
        assert first.shape == (84, 84, 3) and first.dtype == np.uint8
        assert env.observation_space.contains(first)
        for _ in range(8):
            moved = env.step(np.array([1.0, -1.0, 1.0, 1.0], np.float32))[0]
        assert (moved != first).any(-1).mean() > 0.02  # the arm moved: > 2% of pixels changed
        np.testing.assert_array_equal(env.reset(seed=5)[0], first)  # same state, same frame
        assert not np.array_equal(env.reset(seed=6)[0], first)  # another task configuration
    finally:
        env.close()


def test_image_dataset_holds_uint8_frames_and_the_state(image_data, monkeypatch):
    did, data, root = image_data
    assert did == "metaworld/button-press/scripted-n1-s0-h0-img84-v0"
    episode = next(minari.load_dataset(did).iterate_episodes())
    frames, states = episode.observations["image"], episode.observations["state"]
    assert frames.dtype == np.uint8 and frames.shape == (len(episode.actions) + 1, 84, 84, 3)
    assert states.shape == (len(episode.actions) + 1, 39)
    assert data.images.shape == (len(data.actions), 84, 84, 3) and data.obs_dim == 39
    assert bool(data.success[0])
    env = mw.make_env(TASK, obs="image")
    try:  # the recorded frames are the evaluation env's observations
        np.testing.assert_array_equal(env.reset(seed=mw.demo_seeds(1)[0])[0], frames[0])
    finally:
        env.close()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    monkeypatch.setattr(mw, "scripted_episode", lambda *a, **k: pytest.fail("re-rendered"))
    assert mw.collect(TASK, 1, hold_steps=0, obs="image", progress=False) == did  # cached
    assert mw.dataset_id(TASK, 1, 0, 0) != did  # the state dataset is another id


def test_image_run_trains_end_to_end_and_resumes(image_data, tmp_path):
    _, data, _ = image_data
    suite = get_suite("metaworld")
    config = suite.config("quick", obs="image", steps=4, batch_size=2, k=20, window=40,
                          hidden="32", eval_episodes=0, checkpoint_every=2, log_every=2)
    assert config.encoder == "conv"
    result = run.train_run(suite, TASK, config, tmp_path / "run", dataset=data)
    assert result["steps"] == 4 and result["config"]["obs"] == "image"
    assert np.isfinite(result["train"]["loss"])
    longer = run.train_run(suite, TASK, config.replace(steps=6), tmp_path / "run", dataset=data)
    assert longer["resumed_from"] == 4 and longer["steps"] == 6
    steps = [json.loads(line)["step"] for line in
             (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6]


def test_vectorised_image_evaluation_matches_the_one_env_loop():
    short = functools.partial(mw.make_env, TASK, obs="image", max_episode_steps=8)
    torch.manual_seed(0)
    records = assert_matches_one_env_loop(short, 0, 4, mw.eval_seeds(3, seed=1), encoder="conv",
                                          num_envs=2)
    assert [r.length for r in records] == [8, 8, 8]


def test_rendering_process_exits_without_egl_errors(tmp_path):
    script = ("from preforl.data import metaworld as mw\n"
              f"env = mw.make_env({TASK!r}, obs='image')\n"
              "env.reset(seed=0)\n"
              "env.close()\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120, cwd=str(tmp_path), env={**_env(), "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 0, proc.stderr
    assert "EGL" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr


def _env() -> dict[str, str]:
    """This process's environment with the repository importable from anywhere."""
    import os
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [root, *filter(None, [os.environ.get("PYTHONPATH")])])}


@pytest.mark.slow
def test_image_commands_collect_train_and_evaluate(tmp_path, monkeypatch, capsys):
    """The CLI on 2 rendered demos with a real (500-frame) evaluation episode: minutes."""
    from preforl.__main__ import main

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    assert main(["collect", "--suite", "metaworld", "--task", TASK, "--episodes", "2",
                 "--obs", "image"]) == 0
    did = capsys.readouterr().out.strip()
    assert did == mw.dataset_id(TASK, 2, obs="image") and store.dataset_exists(did)
    monkeypatch.setattr(mw, "load", functools.partial(mw.load, episodes=2))
    monkeypatch.setattr(mw, "collect", functools.partial(mw.collect, episodes=2))
    data = mw.load(TASK, obs="image")
    suite = get_suite("metaworld")
    config = suite.config("quick", obs="image", steps=3, batch_size=2, hidden="32",
                          eval_episodes=1)
    result = run.train_run(suite, TASK, config, tmp_path / "run", dataset=data)
    assert result["eval"]["episodes"] == 1 and 0 <= result["eval"]["score"] <= 100
    assert run.evaluate_saved_run(tmp_path / "run", episodes=1)["episodes"] == 1
