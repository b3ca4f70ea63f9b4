"""Wall-time estimates for ``--dry-run``: a short calibration measured in this process (seconds
per training step and per evaluation episode at the trials' sizes), cached per machine.

A trial's time is steps x step seconds + its evaluations' episodes x episode seconds (spread
over its 1 + eval-worker jobs), plus a fixed start-up allowance; trials run as many at a time
as the CPUs hold. Evaluation episodes are timed to their time limit (a random policy never
succeeds early), so tasks that end at success take less: the estimate is an upper bound there.
"""

from __future__ import annotations

import functools
import json
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import torch

from preforl.config import TrainConfig
from preforl.data.synthetic import synthetic_dataset
from preforl.evaluate import LocalExecutor, evaluate_policy
from preforl.suites import Suite
from preforl.trainer import Trainer

if TYPE_CHECKING:
    from sweeps.run import SweepPlan

__all__ = ["Calibration", "Estimate", "calibrate", "estimate_plans"]

TRIAL_START_S = 10.0  # an allowance for a trial's start: Ray worker, imports, dataset load
_PROBE_STEPS = 20  # env steps timed per calibration episode


@dataclass(frozen=True)
class Calibration:
    step_seconds: float  # one training step
    episode_seconds: float  # one evaluation episode to its time limit, in its lockstep job
    load: float  # the 1-minute load average when it was measured (busy CPUs slow it down)


def calibrate(suite: Suite, task: str, config: TrainConfig, threads: int) -> tuple[Calibration, bool]:
    """Measures (or reads from the cache) one trial kind; returns it and whether it was
    measured now."""
    cache = _read_cache()
    key = _key(suite, task, config, threads)
    if key in cache and set(cache[key]) == {"step_seconds", "episode_seconds", "load"}:
        return Calibration(**cache[key]), False
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        make_env = (suite.probe_env or suite.env_factory)(task)
        env = make_env()
        try:
            obs_dim = (int(cast(gym.spaces.Box, env.observation_space).shape[0])
                       if config.obs == "state" else 0)
            act_dim = int(cast(gym.spaces.Box, env.action_space).shape[0])
            limit = int(env.spec.max_episode_steps) if env.spec and env.spec.max_episode_steps \
                else 1000
        finally:
            env.close()
        dataset = synthetic_dataset(max(obs_dim, 1), act_dim, trajectories=20,
                                    failures=20 if config.algo == "cpl" or "state" in
                                    config.operators else 0,
                                    images=config.obs == "image")
        trainer = Trainer.create(config.replace(eval_episodes=0, steps=10**6), dataset,
                                 device="cpu")
        step = _time(trainer.train_step, minimum=3, seconds=1.0)
        envs = 2 if config.obs == "image" else suite.eval_envs
        probe = functools.partial(_time_limited, make_env, _PROBE_STEPS)
        trainer.policy.eval()
        started = time.perf_counter()
        with torch.no_grad():
            evaluate_policy(trainer.policy, probe, suite.eval_seeds(task, 0, envs),
                            executor=LocalExecutor("cpu"), num_envs=envs,
                            precision=config.precision)
        per_step = (time.perf_counter() - started) / (_PROBE_STEPS * envs)
    finally:
        torch.set_num_threads(previous)
    measured = Calibration(step_seconds=step, episode_seconds=per_step * limit,
                           load=os.getloadavg()[0])
    cache[key] = measured.__dict__
    _write_cache(cache)
    return measured, True


@dataclass
class Estimate:
    trials: int
    parallel: int
    train_s: float
    eval_s: float
    start_s: float
    measured: int
    cached: int
    max_load: float = 0.0

    @property
    def wall_s(self) -> float:
        return (self.train_s + self.eval_s + self.start_s) / self.parallel

    def summary(self) -> str:
        return (f"estimated wall time on this machine: {_hours(self.wall_s)} ({self.trials} trials, "
                f"{self.parallel} at a time; trial time {_hours(self.train_s)} training, "
                f"{_hours(self.eval_s)} evaluation, {_hours(self.start_s)} start-up at "
                f"{TRIAL_START_S:g} s a trial); calibration: {self.measured} measured now, "
                f"{self.cached} from {_cache_path()}. Evaluation episodes are counted to their "
                f"time limit: an upper bound for tasks that end at success"
                + (f". Measured while the machine was busy (load average up to "
                   f"{self.max_load:.1f} on {os.cpu_count()} CPUs): the estimate is high; delete "
                   f"the cache and rerun on an idle machine" if self.max_load > (os.cpu_count()
                                                                                 or 1) else ""))


def estimate_plans(plans: Sequence[SweepPlan], *, cpus_per_trial: int, eval_workers: int,
                   num_cpus: int | None) -> Estimate:
    cpus = num_cpus or os.cpu_count() or 1
    threads = cpus_per_trial + eval_workers
    estimate = Estimate(trials=0, parallel=max(1, cpus // threads), train_s=0.0, eval_s=0.0,
                        start_s=0.0, measured=0, cached=0)
    for plan in plans:
        for trial in plan.trials:
            config = trial.config(plan.suite)
            calibration, fresh = calibrate(plan.suite.for_obs(config.obs), trial.task, config,
                                           threads)
            estimate.measured += fresh
            estimate.cached += not fresh
            estimate.max_load = max(estimate.max_load, calibration.load)
            interval = max(1, config.eval_every or config.steps)
            evaluations = math.ceil(config.steps / interval) if config.eval_episodes else 0
            estimate.trials += 1
            estimate.train_s += config.steps * calibration.step_seconds
            estimate.eval_s += (evaluations * config.eval_episodes * calibration.episode_seconds
                                / (1 + eval_workers))
            estimate.start_s += TRIAL_START_S
    return estimate


def _time_limited(make_env: Callable[[], gym.Env], steps: int) -> gym.Env:
    return gym.wrappers.TimeLimit(make_env(), max_episode_steps=steps)


def _time(step: Callable[[], Any], *, minimum: int, seconds: float) -> float:
    step()  # warm-up: first-call allocations and kernel selection
    count, started = 0, time.perf_counter()
    while count < minimum or time.perf_counter() - started < seconds:
        step()
        count += 1
    return (time.perf_counter() - started) / count


def _key(suite: Suite, task: str, config: TrainConfig, threads: int) -> str:
    sizes = {name: getattr(config, name) for name in (
        "obs", "encoder", "hidden", "batch_size", "k", "precision", "policy", "operators",
        "algo")}
    machine = f"{platform.machine()}-{platform.processor() or platform.node()}-{os.cpu_count()}"
    return json.dumps([suite.name, task, sizes, threads, torch.__version__, machine],
                      sort_keys=True, default=str)


def _cache_path() -> Path:
    """``$PREFORL_CACHE/calibration.json`` (default ``~/.cache/preforl``)."""
    root = os.environ.get("PREFORL_CACHE") or Path.home() / ".cache" / "preforl"
    return Path(root) / "calibration.json"


def _read_cache() -> dict[str, Any]:
    try:
        return dict(json.loads(_cache_path().read_text()))
    except (OSError, ValueError):
        return {}


def _write_cache(cache: dict[str, Any]) -> None:
    path = _cache_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(cache, indent=1) + "\n")
    tmp.replace(path)


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"
