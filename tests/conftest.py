"""Shared fixtures: an empty Minari datasets folder per test, a synthetic toy dataset whose expert
action is a known function of state, and a local 2-core Ray for the modules that run real
sweeps, with a reader of their runs."""

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow import MlflowClient

from preforl.data.trajectories import Episode, TrajectoryDataset

# The tests train tiny models, which a second torch thread does not speed up; on a shared
# 2-core machine its idle OpenMP thread waits for a busy core instead, and a toy BC's 600 steps
# took 20-30 s with two threads against 1.4-3 s with one (docs/benchmarks.md). The processes the
# tests start (train commands, Ray's workers) inherit the variable; a sweep's trial still sets
# its own threads to its CPUs.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)

TOY_OBS, TOY_ACT = 6, 3
ROOT = Path(__file__).resolve().parents[1]
PROJECT_PACKAGES = ("preforl", "sweeps", "tracking")


def project_records(caplog: pytest.LogCaptureFixture) -> list:
    """The log records the project's own modules wrote: a test of what the project logs must not
    hear a library's (MLflow's "Creating initial MLflow database tables...", at its own level, on
    a logger that pytest 9's capture hears even though it does not propagate)."""
    return [r for r in caplog.records if r.name.split(".")[0] in PROJECT_PACKAGES]


def toy_expert(obs: np.ndarray) -> np.ndarray:
    weights = np.linspace(-1, 1, TOY_OBS * TOY_ACT).reshape(TOY_OBS, TOY_ACT)
    return np.tanh(obs @ weights)


def make_toy_dataset(n_success=16, n_failure=8, length=60, seed=0, short_every=0):
    """Expert episodes (success) follow ``toy_expert``; failures act at random. Rewards are the
    negative distance of the action to the expert's, so failures score lower (state degrader).
    ``short_every`` makes every n-th success episode 10 steps long (masked segments)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_success + n_failure):
        success = i < n_success
        n = 10 if success and short_every and i % short_every == 0 else length
        obs = np.cumsum(rng.normal(0, 0.3, (n, TOY_OBS)), axis=0)
        expert = toy_expert(obs)
        actions = expert if success else rng.uniform(-1, 1, (n, TOY_ACT))
        rewards = -np.linalg.norm(actions - expert, axis=1)
        episodes.append(Episode(obs, actions, rewards, success))
    return TrajectoryDataset.from_episodes(episodes, -np.ones(TOY_ACT), np.ones(TOY_ACT), "toy")


@pytest.fixture
def root(tmp_path, monkeypatch):
    """An empty Minari datasets folder of the test's own (``MINARI_DATASETS_PATH``)."""
    path = tmp_path / "datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


@pytest.fixture
def toy_dataset():
    return make_toy_dataset()


def assert_matches_one_env_loop(make_env, obs_dim, act_dim, seeds, encoder=None, hidden=(16,),
                                **options):
    """Vectorised evaluation of a small random policy (on images with ``encoder``) against one
    env per episode; returns the vectorised records. Batched and single-row float32 matmuls
    round differently, so returns agree closely rather than exactly."""
    import torch

    from preforl.evaluate import EvalJob, PolicySnapshot, evaluate_policy, run_episodes
    from preforl.policy import MLPPolicy

    policy = MLPPolicy(obs_dim, act_dim, hidden, kind="fixed_var", encoder=encoder,
                       action_low=-torch.ones(act_dim), action_high=torch.ones(act_dim))
    stop = options.pop("stop_on_success", False)
    precision = options.pop("precision", "fp32")
    vectorised = evaluate_policy(policy, make_env, seeds, stop_on_success=stop,
                                 precision=precision, **options)
    snapshot = PolicySnapshot.of(policy)
    single = [run_episodes(EvalJob(make_env, snapshot, (s,), num_envs=1, stop_on_success=stop,
                                   precision=precision))[0] for s in seeds]
    assert [r.seed for r in vectorised] == list(seeds)
    tolerance = 1e-5 if precision == "fp32" else 1e-2  # bf16 rounds each layer's output
    for a, b in zip(vectorised, single, strict=True):
        assert (a.seed, a.length, a.success) == (b.seed, b.length, b.success)
        assert a.episode_return == pytest.approx(b.episode_return, rel=tolerance, abs=1e-9)
    return vectorised


@pytest.fixture(autouse=True, scope="session")
def calibration_cache(tmp_path_factory):
    """The tests' trials and dry runs keep their timing figures (``sweeps/estimate.py``) in a
    temp cache, inherited by subprocesses and Ray workers, never in this machine's."""
    os.environ["PREFORL_CACHE"] = str(tmp_path_factory.mktemp("preforl-cache"))


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    """A local 2-core Ray for one test module, its workers reading a fresh datasets folder and
    importing the repository and ``tests/`` (test trainables live there)."""
    with local_ray_session(tmp_path_factory.mktemp("datasets")):
        yield


@contextlib.contextmanager
def local_ray_session(datasets, *paths):
    """A local 2-core Ray whose workers read the datasets folder ``datasets`` and import the
    repository, ``tests/`` and the folders ``paths`` (Ray's workers inherit the environment
    of ``ray.init``, not the driver's sys.path)."""
    import ray

    saved = {k: os.environ.get(k) for k in ("MINARI_DATASETS_PATH", "PYTHONPATH")}
    os.environ["MINARI_DATASETS_PATH"] = str(datasets)  # inherited by Ray's workers
    os.environ["PYTHONPATH"] = os.pathsep.join(str(p) for p in (ROOT, ROOT / "tests", *paths))
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        yield
    finally:
        ray.shutdown()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def sweep_runs(uri, experiment):
    """A sweep's MLflow client, its one parent run and its child runs (each under the parent)."""
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name(experiment).experiment_id])
    parents = [r for r in runs if "sweep" in r.data.tags]
    kids = [r for r in runs if "trial_key" in r.data.tags]
    assert len(parents) == 1
    assert all(r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for r in kids)
    return client, parents[0], kids


def driver_env(tmp_path):
    """The environment of a sweep driver started as a subprocess: datasets in ``tmp_path``,
    the repository importable (by it and its Ray workers)."""
    return {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "datasets"),
            "PYTHONPATH": str(ROOT)}


def start_and_stop(argv, env, folder, pattern, stop=signal.SIGKILL, wait_s=400):
    """Starts a sweep driver (``argv``, in the repository root, in its own session), waits up to
    ``wait_s`` for a file matching the glob ``pattern`` under ``folder``, then stops it: Ctrl-C
    first when ``stop`` is SIGINT (Tune saves its state and stops), then SIGKILL of its whole
    session (the driver and its local Ray). Returns the driver's exit code (negative: the
    signal that ended it)."""
    driver = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + wait_s
    while time.time() < deadline and not list(folder.glob(pattern)) and driver.poll() is None:
        time.sleep(0.2)
    assert list(folder.glob(pattern)), f"nothing matched {folder / pattern} in {wait_s} s"
    if stop == signal.SIGINT:
        driver.send_signal(signal.SIGINT)
        driver.wait(timeout=120)
    code = driver.poll()
    with contextlib.suppress(ProcessLookupError):
        os.killpg(driver.pid, signal.SIGKILL)
    return driver.wait() if code is None else code
