"""The metaworld-full-demos suite: MetaWorld's tasks with demonstrations that run the scripted
policy for the whole episode, a reading of the gap to the paper (its data may not stop early)."""

import minari

from preforl.data import metaworld as mw
from preforl.suites import get_suite


def test_full_length_demonstrations_run_to_the_time_limit(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    full, stopped = get_suite("metaworld-full-demos"), get_suite("metaworld")
    assert full.tasks == stopped.tasks and full.profiles == stopped.profiles
    did = full.collect("door-open", episodes=2, progress=False)
    assert did == mw.dataset_id("door-open", 2, 0, mw.MAX_EPISODE_STEPS)
    lengths = [len(ep.actions) for ep in minari.load_dataset(did).iterate_episodes()]
    assert lengths == [mw.MAX_EPISODE_STEPS] * 2  # not first success + 25 steps
    short = stopped.collect("door-open", episodes=2, progress=False)
    short_lengths = [len(ep.actions) for ep in minari.load_dataset(short).iterate_episodes()]
    assert all(n < mw.MAX_EPISODE_STEPS for n in short_lengths)
