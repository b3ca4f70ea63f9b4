"""MetaWorld end to end: collect -> train -> evaluate -> result.json, and the evaluator."""

import json

import numpy as np

from preforl.__main__ import main
from preforl.data import metaworld
from tests.conftest import assert_matches_one_env_loop

TASK = "button-press"  # short scripted demos: fast to collect


def test_train_command_end_to_end_and_resume(root, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--suite", "metaworld", "--task", TASK, "--profile", "quick",
            "--set", "steps=30", "--set", "hidden=32,32", "--set", "eval_episodes=2",
            "--set", "eval_every=15", "--set", "checkpoint_every=10", "--set", "log_every=5",
            "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["steps"] == 30 and result["dataset_id"] == metaworld.dataset_id(TASK)
    assert result["config"]["k"] == 100 and result["config"]["hidden"] == "32,32"
    assert 0 <= result["eval"]["score"] <= 100 and result["eval"]["episodes"] == 2
    assert np.isfinite(result["train"]["loss"])
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if "eval/score" in r] == [15, 30]
    assert [r["step"] for r in lines if "train/loss" in r] == [5, 10, 15, 20, 25, 30]

    # The finished run is not retrained; a longer budget resumes from its checkpoint.
    assert main(argv) == 0
    assert json.loads((out / "result.json").read_text())["resumed_from"] is None
    assert main([*argv, "--set", "steps=40"]) == 0
    longer = json.loads((out / "result.json").read_text())
    assert longer["resumed_from"] == 30 and longer["steps"] == 40
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and max(steps) == 40
    capsys.readouterr()
    assert main(["evaluate", "--run", str(out), "--episodes", "1"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1


def test_vectorised_evaluation_matches_the_one_env_loop():
    records = assert_matches_one_env_loop(lambda: metaworld.make_env(TASK), 39, 4,  # noqa: E731
                                          metaworld.eval_seeds(5, seed=3), num_envs=3, jobs=2)
    assert all(r.length == metaworld.MAX_EPISODE_STEPS for r in records if not r.success)
