"""The episode stash behind resumable, shared dataset generation (``preforl/data/episode_stash.py``):
stashed episodes round-trip, a collect reads what others stashed, claims and their takeover, and
atomic writes from two threads at once."""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time

import numpy as np

from preforl.data import episode_stash
from preforl.data import minari_store as store
from preforl.data.episode_stash import EpisodeStash, _write_atomic


def test_a_stash_round_trips_and_one_of_other_code_is_dropped(root):
    rng = np.random.default_rng(0)
    record = store.MinariEpisode(
        {"image": rng.integers(0, 255, (3, 2, 2, 3), dtype=np.uint8), "state": rng.normal(size=(3, 4))},
        rng.normal(size=(2, 4)).astype(np.float32), np.array([0.5, 1.0]), np.zeros(2, bool),
        np.array([False, True]), {"success": np.array([False, True])}, None)
    flat = store.MinariEpisode(np.ones((3, 4)), np.ones((2, 1)), np.zeros(2), np.zeros(2, bool),
                               np.ones(2, bool), {}, 7)
    EpisodeStash("ns/task-v0", {"version": 1}).add(0, record)
    EpisodeStash("ns/task-v0", {"version": 1}).add(1, flat)
    again = EpisodeStash("ns/task-v0", {"version": 1})
    again.prepare()
    first, second, third = (again.get(i) for i in range(3))
    assert third is None
    for key in ("image", "state"):
        np.testing.assert_array_equal(first.observations[key], record.observations[key])
        assert first.observations[key].dtype == record.observations[key].dtype
    for name in ("actions", "rewards", "terminations", "truncations"):
        np.testing.assert_array_equal(getattr(first, name), getattr(record, name))
    np.testing.assert_array_equal(first.infos["success"], record.infos["success"])
    assert first.seed is None and second.seed == 7 and second.infos == {}
    np.testing.assert_array_equal(second.observations, flat.observations)
    other = EpisodeStash("ns/task-v0", {"version": 2})
    other.prepare()
    assert other.get(0) is None and not list((root / ".preforl-partial").rglob("*.npz"))
    other.clear()
    assert not (root / ".preforl-partial").exists()


def test_a_collect_reads_what_others_stashed_and_its_bar_counts_every_demo(root):
    def episode(seed):
        return store.MinariEpisode(np.full((2, 1), seed), np.ones((1, 1)), np.zeros(1),
                                   np.zeros(1, bool), np.ones(1, bool),
                                   {"success": np.array([seed % 2 == 0])}, seed)

    other, mine = EpisodeStash("ns/task-v0", {}), EpisodeStash("ns/task-v0", {})
    mine.prepare()
    made, counted = [], []

    class Bar:
        def update(self, n):
            counted.append(n)

        def set_postfix(self, success):
            self.success = success

    def make(seed):
        made.append(seed)
        if seed == 10:  # meanwhile the other collect stashes demos 1 and 3
            other.add(1, episode(11))
            other.add(3, episode(13))
        return episode(seed)

    bar = Bar()
    records = mine.gather([10, 11, 12, 13, 14], make, bar=bar, published=lambda: False)
    assert made == [10, 12, 14] and [r.seed for r in records] == [10, 11, 12, 13, 14]
    assert sum(counted) == 5 and bar.success == 3


def test_a_claim_is_taken_over_only_when_its_generator_is_gone(root):
    mine, theirs = EpisodeStash("ns/task-v0", {}), EpisodeStash("ns/task-v0", {})
    mine.prepare()
    assert mine.claim(0) and not theirs.claim(0)  # live, this host
    theirs.release(0)  # not theirs to give up
    assert not theirs.claim(0)
    mine.release(0)
    assert theirs.claim(0)
    ended = subprocess.run(["sh", "-c", "echo $$"], capture_output=True, text=True, check=True)
    claim = mine.folder / ".000001.claim"
    claim.write_text(f"{socket.gethostname()} {int(ended.stdout)} killed")
    assert mine.claim(1) and claim.read_text().startswith(f"{socket.gethostname()} {os.getpid()} ")
    claim = mine.folder / ".000002.claim"
    claim.write_text("another-host 1 remote")
    assert not mine.claim(2)  # another host's claim is trusted while it is recent
    old = time.time() - episode_stash.STALE_CLAIM_S - 1
    os.utime(claim, (old, old))
    assert mine.claim(2)
    flat = store.MinariEpisode(np.ones((2, 1)), np.ones((1, 1)), np.zeros(1), np.zeros(1, bool),
                               np.ones(1, bool), {}, 3)
    theirs.add(3, flat)
    assert not mine.claim(3)  # stashed already
    assert sorted(p.name for p in mine.folder.glob(".*.claim")) == [
        ".000000.claim", ".000001.claim", ".000002.claim"]


def test_two_threads_writing_one_stash_file_at_once_both_succeed(tmp_path):
    """Two generations in one process (threads) may write the manifest together: both hold
    their temporary file open at once, and each rename must still find its own."""
    both_open = threading.Barrier(2, timeout=10)
    failures: list[BaseException] = []

    def slow(f):
        f.write(b"{}")
        both_open.wait()

    def write() -> None:
        try:
            _write_atomic(tmp_path / "fingerprint.json", slow)
        except OSError as error:  # the rename of a temporary file another writer took
            failures.append(error)

    threads = [threading.Thread(target=write) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert failures == []
    assert [p.name for p in tmp_path.iterdir()] == ["fingerprint.json"]
    assert (tmp_path / "fingerprint.json").read_bytes() == b"{}"
