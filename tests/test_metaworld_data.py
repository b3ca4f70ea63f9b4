"""MetaWorld seeding, scripted demonstrations and the Minari store (tiny datasets in a temp dir)."""

from __future__ import annotations

import json
import os
import threading
import time

import gymnasium as gym
import metaworld
import minari
import numpy as np
import pytest
from metaworld.policies import ENV_POLICY_MAP

from preforl.data import metaworld as mw
from preforl.data import minari_store as store
from preforl.data.trajectories import DatasetError

pytestmark = pytest.mark.filterwarnings("ignore:Constant.*too high")  # metaworld policies
TASK = "button-press"  # short scripted demos (~60 steps to success)


def _policy(task: str = TASK):
    return ENV_POLICY_MAP[mw.env_name(task)]()


def test_tasks_are_metaworld_v3_with_scripted_policies():
    assert len(mw.TASKS) == len(set(mw.TASKS)) == 16
    for task in mw.TASKS:
        assert f"{task}-v3" in metaworld.ALL_V3_ENVIRONMENTS
        assert f"{task}-v3" in ENV_POLICY_MAP


def test_env_spaces_and_registration():
    env = mw.make_env("door-open")
    assert env.spec.id == mw.ENV_ID and env.spec.max_episode_steps == 500
    assert env.observation_space.shape == (39,) and env.action_space.shape == (4,)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float64 and env.observation_space.contains(obs)
    assert np.any(obs[-3:] != 0)  # goal observable
    json.loads(env.spec.to_json())  # serialisable, so Minari can store it
    env.close()


def test_reset_seed_determines_initial_condition():
    env = mw.make_env("door-open")
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=8)
    for _ in range(5):
        env.step(env.action_space.sample())
    c, _ = env.reset(seed=7)
    fresh, _ = mw.make_env("door-open").reset(seed=7)
    np.testing.assert_array_equal(a, c)
    np.testing.assert_array_equal(a, fresh)
    assert not np.allclose(a, b)


def test_demo_and_eval_seeds_give_disjoint_initial_conditions():
    demo, evals = mw.demo_seeds(20), mw.eval_seeds(20, seed=0)
    assert not set(demo) & set(evals)
    assert not set(mw.demo_seeds(20, 1)) & set(demo)  # other dataset seeds: other episodes
    assert max(mw.demo_seeds(mw.SEED_BLOCK, 99)) < mw.EVAL_SEED_BASE <= min(evals)
    with pytest.raises(ValueError):
        mw.demo_seeds(10, mw.EVAL_SEED_BASE // mw.SEED_BLOCK)
    env = mw.make_env(TASK)
    starts = np.array([env.reset(seed=s)[0] for s in demo + evals])
    dist = np.linalg.norm(starts[:, None] - starts[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    assert dist.min() > 1e-6  # 40 distinct configurations, none shared by demo and eval
    # unlike Meta-World/MT1, whose resets cycle through 50 configurations fixed at make
    assert len({tuple(np.round(s[-3:], 9)) for s in starts}) == 40


def test_scripted_rollout_is_a_function_of_the_seed():
    first = mw.scripted_episode(mw.make_env(TASK), _policy(), seed=3)
    other = mw.make_env(TASK)  # with history and a different global numpy state
    mw.scripted_episode(other, _policy(), seed=11)
    np.random.seed(123)
    again = mw.scripted_episode(other, _policy(), seed=3)
    for name in ("observations", "actions", "rewards", "truncations"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    reset_obs, _ = mw.make_env(TASK).reset(seed=3)
    np.testing.assert_array_equal(first.observations[0], reset_obs)  # not edited by the policy


def test_door_open_policy_does_not_corrupt_recorded_observations():
    env = mw.make_env("door-open")
    rec = mw.scripted_episode(env, _policy("door-open"), seed=0, hold_steps=0)
    reset_obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(rec.observations[0], reset_obs)


def test_collect_writes_a_minari_dataset(root):
    did = mw.collect(TASK, 3, hold_steps=5, progress=False)
    assert did == mw.dataset_id(TASK, 3, 0, 5) == f"metaworld/{TASK}/scripted-n3-s0-h5-v0"
    data = minari.load_dataset(did, download=False)
    assert data.total_episodes == 3
    assert data.observation_space.shape == (39,) and data.action_space.shape == (4,)
    seeds = [m["seed"] for m in data.storage.get_episode_metadata(range(3))]
    assert seeds == mw.demo_seeds(3)
    env = data.recover_environment()
    for ep, seed in zip(data.iterate_episodes(), seeds, strict=True):
        t = len(ep.actions)
        assert ep.observations.shape == (t + 1, 39) and ep.actions.shape == (t, 4)
        assert ep.actions.dtype == np.float32 and np.abs(ep.actions).max() <= 1
        assert ep.rewards.shape == ep.terminations.shape == ep.truncations.shape == (t,)
        assert ep.infos["success"].shape == (t,) and ep.infos["success"].dtype == bool
        assert ep.truncations[-1] and not ep.truncations[:-1].any()
        np.testing.assert_array_equal(env.reset(seed=seed)[0], ep.observations[0])
    meta = data.storage.metadata
    assert meta["preforl_env_id"] == mw.ENV_ID and json.loads(meta["preforl_env_kwargs"]) == {
        "task": TASK}


def test_load_gives_trajectories_to_first_success_plus_hold(root):
    mw.collect(TASK, 3, hold_steps=5, progress=False)
    data = mw.load(TASK, 3, hold_steps=5)
    assert data.obs_dim == 39 and data.act_dim == 4 and data.dataset_id == mw.dataset_id(
        TASK, 3, 0, 5)
    assert len(data.positive) > 0
    torch_low, torch_high = data.action_low.numpy(), data.action_high.numpy()
    np.testing.assert_array_equal(torch_low, -np.ones(4))
    np.testing.assert_array_equal(torch_high, np.ones(4))
    for i, ep in enumerate(minari.load_dataset(mw.dataset_id(TASK, 3, 0, 5)).iterate_episodes()):
        success = ep.infos["success"]
        expected = min(int(np.argmax(success)) + 1 + 5, 500) if success.any() else 500
        assert int(data.lengths[i]) == expected
        assert bool(data.success[i]) == bool(success.any())
        start = int(data.starts[i])
        np.testing.assert_allclose(data.observations[start].numpy(), ep.observations[0],
                                   rtol=1e-6)


def test_collect_is_cached_and_reproducible(root, tmp_path, monkeypatch):
    did = mw.collect(TASK, 2, progress=False)
    main = root / did / "data" / "main_data.hdf5"
    stamp, digest = main.stat().st_mtime_ns, store.dataset_digest(did)
    assert len(digest) == 16 and digest == store.dataset_digest(did)

    def fail(*args, **kwargs):
        raise AssertionError("cached dataset was regenerated")

    monkeypatch.setattr(mw, "write_dataset", fail)
    monkeypatch.setattr(mw, "scripted_episode", fail)
    assert mw.collect(TASK, 2, progress=False) == did
    assert main.stat().st_mtime_ns == stamp
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "again"))
    assert store.dataset_digest(mw.collect(TASK, 2, progress=False)) == digest


def test_stopped_collect_resumes_where_it_stopped(root, tmp_path, monkeypatch):
    real = mw.scripted_episode
    made = []

    def stop_at_the_third(env, policy, seed, *args):
        if len(made) == 2:
            raise KeyboardInterrupt
        made.append(seed)
        return real(env, policy, seed, *args)

    monkeypatch.setattr(mw, "scripted_episode", stop_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        mw.collect(TASK, 3, progress=False)
    did = mw.dataset_id(TASK, 3)
    stash = root / ".preforl-partial" / did
    assert not (root / did).exists()
    assert sorted(p.name for p in stash.glob("*.npz")) == ["000000.npz", "000001.npz"]
    made.clear()
    monkeypatch.setattr(mw, "scripted_episode", lambda env, policy, seed, *args: (
        made.append(seed), real(env, policy, seed, *args))[1])
    assert mw.collect(TASK, 3, progress=False) == did
    assert made == mw.demo_seeds(3)[2:]  # only the demo the stopped collect had not made
    assert not (root / ".preforl-partial").exists()
    resumed = store.dataset_digest(did)
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "uninterrupted"))
    assert store.dataset_digest(mw.collect(TASK, 3, progress=False)) == resumed


def test_concurrent_collects_share_the_demos_and_write_the_same_dataset(root, tmp_path,
                                                                         monkeypatch):
    """Two collects of one dataset at once (two trials of a task starting together) each make
    some of the demos, none twice, and the dataset is the one a single collect writes."""
    real = mw.scripted_episode
    made: list[tuple[str, int]] = []

    def slow(env, policy, seed, *args):  # long enough for the other collect to claim the next
        made.append((threading.current_thread().name, seed))
        time.sleep(0.3)
        return real(env, policy, seed, *args)

    monkeypatch.setattr(mw, "scripted_episode", slow)
    threads = [threading.Thread(target=mw.collect, args=(TASK, 6), kwargs={"progress": False},
                                name=name) for name in ("first", "second")]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(seed for _, seed in made) == mw.demo_seeds(6)  # each demo made once
    assert {name for name, _ in made} == {"first", "second"}
    assert not (root / ".preforl-partial").exists()
    shared = store.dataset_digest(mw.dataset_id(TASK, 6))
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "alone"))
    assert store.dataset_digest(mw.collect(TASK, 6, progress=False)) == shared


@pytest.mark.parametrize("where", ["after_create", "inside_hdf5_write"])
def test_interrupted_write_leaves_nothing(root, monkeypatch, where):
    if where == "after_create":
        real = minari.create_dataset_from_buffers

        def broken(*args, **kwargs):
            real(*args, **kwargs)
            raise KeyboardInterrupt

        monkeypatch.setattr(minari, "create_dataset_from_buffers", broken)
    else:
        from minari.dataset._storages.hdf5_storage import HDF5Storage

        real_update = HDF5Storage.update_episodes

        def broken(self, episodes):
            real_update(self, list(episodes)[:1])
            raise KeyboardInterrupt

        monkeypatch.setattr(HDF5Storage, "update_episodes", broken)
    did = mw.dataset_id(TASK, 2)
    with pytest.raises(KeyboardInterrupt):
        mw.collect(TASK, 2, progress=False)
    assert not (root / did).exists()
    assert not list(root.glob(".preforl-tmp-*"))
    assert os.environ["MINARI_DATASETS_PATH"] == str(root)
    monkeypatch.undo()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert mw.collect(TASK, 2, progress=False) == did
    assert minari.load_dataset(did).total_episodes == 2


def test_missing_dataset_names_id_folder_and_fix(root):
    with pytest.raises(DatasetError) as err:
        mw.load("door-open", 7)
    msg = str(err.value)
    assert mw.dataset_id("door-open", 7) in msg and str(root) in msg
    assert "python -m preforl collect --suite metaworld --task door-open --episodes 7" in msg
    with pytest.raises(DatasetError) as err:
        store.load_trajectories("D4RL/door/expert-v2")
    assert "minari download D4RL/door/expert-v2" in str(err.value)
    assert "D4RL/door/expert-v2" in str(err.value) and str(root) in str(err.value)


def test_unknown_task_lists_valid_tasks(root):
    for call in (lambda: mw.collect("reach"), lambda: mw.make_env("reach"),
                 lambda: mw.load("reach")):
        with pytest.raises(ValueError) as err:
            call()
        assert isinstance(err.value, DatasetError)
        assert all(task in str(err.value) for task in mw.TASKS)


def test_generic_store_dict_observations_and_return_rule(root):
    """Dict observations are flattened (observation, desired_goal); unserialisable specs fall
    back to metadata; return thresholds define success when infos lack it."""
    space = gym.spaces.Dict({
        "observation": gym.spaces.Box(-1, 1, (3,)), "achieved_goal": gym.spaces.Box(-1, 1, (2,)),
        "desired_goal": gym.spaces.Box(-1, 1, (2,))})
    act = gym.spaces.Box(-2.0, 2.0, (2,), dtype=np.float32)
    rng = np.random.default_rng(0)
    eps = []
    for t, reward in ((4, 1.0), (6, 0.0)):
        obs = {k: rng.uniform(-1, 1, (t + 1, s.shape[0])) for k, s in space.spaces.items()}
        eps.append(store.MinariEpisode(obs, rng.uniform(-2, 2, (t, 2)).astype(np.float32),
                                       np.full(t, reward), np.zeros(t, bool),
                                       np.eye(1, t, t - 1, dtype=bool)[0]))
    kwargs = dict(env_id="Meta-World/MT1", env_kwargs={"env_name": "door-open-v3"},
                  observation_space=space, action_space=act, description="synthetic")
    assert store.write_dataset("test/dict-v0", eps, **kwargs)
    assert not store.write_dataset("test/dict-v0", eps, **kwargs)  # cache: not rewritten
    meta = minari.load_dataset("test/dict-v0").storage.metadata
    assert "env_spec" not in meta and meta["preforl_env_id"] == "Meta-World/MT1"
    with pytest.raises(DatasetError, match="success_from_return"):
        store.load_trajectories("test/dict-v0")
    data = store.load_trajectories("test/dict-v0", store.success_from_return(2.0))
    assert data.obs_dim == 5 and data.lengths.tolist() == [4, 6]
    assert data.success.tolist() == [True, False]
    np.testing.assert_allclose(data.observations[0].numpy(), np.concatenate(
        [eps[0].observations["observation"][0], eps[0].observations["desired_goal"][0]]),
        rtol=1e-6)
    np.testing.assert_array_equal(data.action_high.numpy(), [2.0, 2.0])
