"""benchmarks/campaign_throughput.py on hand-made trial folders: what counts as running, the
stops left out of the wall time, and the overhead against the trials' own compute."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location(
    "campaign_throughput", ROOT / "benchmarks" / "campaign_throughput.py")
assert spec is not None and spec.loader is not None
throughput = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = throughput  # its dataclasses look their module up
spec.loader.exec_module(throughput)


def trial(folder: Path, name: str, reports: list[tuple[float, float, int]]) -> None:
    """``reports``: (timestamp, seconds of its iteration, step); 100 training and 20
    evaluation seconds each, 3 steps in all."""
    (folder / name).mkdir(parents=True)
    rows = [{"timestamp": ts, "time_this_iter_s": took, "time_total_s": took * (i + 1),
             "step": step, "train_seconds": 100.0, "eval_seconds": 20.0,
             "config": {"spec": {"values": {"steps": 3}}}}
            for i, (ts, took, step) in enumerate(reports)]
    (folder / name / "result.json").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_a_stop_is_left_out_of_the_wall_time_and_the_overhead(tmp_path):
    # trial a: runs 0-300 s; trial b: 0-200 s, then stopped for an hour, then 3800-3900 s
    trial(tmp_path, "a", [(125, 125, 1), (250, 125, 2), (300, 50, 3)])
    trial(tmp_path, "b", [(100, 100, 1), (200, 100, 2), (3900, 100, 3)])
    (span,) = throughput.trial_times(tmp_path / "a").spans
    assert span == (0, 300)
    assert throughput.trial_times(tmp_path / "b").spans == ((0, 200), (3800, 3900))
    figures = throughput.summary([tmp_path])
    assert figures["wall_s"] == 3900 and figures["stopped_s"] == 3500  # active: 0-300, 3800-3900
    assert figures["concurrency"] == 2 and figures["compute_s"] == 6 * 120
    assert figures["overhead"] == pytest.approx(1 - 720 / (400 * 2))
    assert figures["trials_per_hour"] == pytest.approx(3600 * 2 / 400)


def test_a_trial_starting_in_its_reused_process_as_the_last_one_reports_is_not_a_third(
        tmp_path):
    """Report timestamps are whole seconds: the next trial in a reused process may seem to
    start a fraction of a second before the previous one's last report."""
    trial(tmp_path, "a", [(100, 100, 1), (200, 100, 2), (300, 100, 3)])
    trial(tmp_path, "b", [(100, 100, 1), (200, 100, 2), (300, 100, 3)])
    trial(tmp_path, "c", [(399.6, 100, 1), (500, 100, 2), (600, 100, 3)])  # after a, reused
    assert throughput.summary([tmp_path])["concurrency"] == 2
