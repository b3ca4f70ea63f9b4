"""Wall-time estimates for ``--dry-run``: seconds per training step and per evaluation episode
at the trials' sizes, on this machine, from the best source there is:

1. **finished trials** (``record_trial``): every sweep trial that ends adds its own training and
   evaluation seconds to the per-machine cache, so once a trial kind has run, its estimate is
   what such trials really took (episodes that ended at success included);
2. else finished trials of **kin kinds** (``_kin``): seconds per training step from trials of
   the same suite and sizes on other tasks (a step's cost is the network's and the batch's),
   seconds per episode from trials of the same task and observations with another algorithm
   or setting (an episode's length is the task's and the policy's), else from those of the
   suite's other tasks (their mean: nearer a trained policy's episodes than a probe's);
3. else, for what kin left unknown, a **probe** measured in this process and cached: a few
   training steps on synthetic data (an image step on at most ``_PROBE_IMAGES`` frames, its
   time scaled to the trial's batch) and ``_PROBE_STEPS`` env steps of a random policy,
   extrapolated to the episode's time limit (a random policy never succeeds early, so for
   tasks that end at success this is an upper bound, and a loose one: see docs/benchmarks.md).

A trial's time is steps x step seconds + its evaluations' episodes x episode seconds (spread
over its 1 + eval-worker jobs), plus a fixed start-up allowance; trials run as many at a time
as the CPUs hold."""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import filelock
import gymnasium as gym
import torch

from preforl.config import TrainConfig
from preforl.data.synthetic import synthetic_dataset
from preforl.evaluate import LocalExecutor, evaluate_policy
from preforl.suites import Suite
from preforl.trainer import Trainer
from sweeps.plan import SweepPlan

__all__ = ["Calibration", "Estimate", "NotCalibrated", "calibrate", "estimate_plans", "hours_text",
           "record_trial", "trials_at_a_time"]

TRIAL_START_S = 10.0  # an allowance for a trial's start: Ray worker, imports, dataset load
_PROBE_STEPS = 20  # env steps timed per calibration episode
# Images an image probe's training step encodes at most: the paper's MetaWorld step (64
# segments of 100 frames through a ResNet-50) takes about 20 GB on a CPU, so the probe trains
# on fewer segments and scales its step time by the segments' ratio (an encoder's time is
# about linear in its batch at these sizes)
_PROBE_IMAGES = 128


_PROBE = ("step_seconds", "episode_seconds", "load")


@dataclass(frozen=True)
class Calibration:
    step_seconds: float  # one training step
    episode_seconds: float  # one evaluation episode, in its lockstep job
    load: float  # a probe's 1-minute load average when measured (busy CPUs slow it); 0 else
    # "measured" now, "cached" probe, "observed" in finished trials of the kind, or "kin": in
    # those of kin kinds (a figure they leave unknown is probed, and labelled as the probe)
    source: str = "measured"


class NotCalibrated(LookupError):
    """A trial kind whose figures only a probe measured now would give (``measure=False``)."""


def calibrate(suite: Suite, task: str, config: TrainConfig, threads: int,
              measure: bool = True) -> Calibration:
    """One trial kind's figures: from its finished trials on this machine, else a cached probe,
    else a probe measured now (and cached); not ``measure``: ``NotCalibrated`` instead of a
    probe (a sweep's start estimates from what is known, in no time)."""
    cache = _read_cache()
    key = _key(suite, task, config, threads)
    observed = cache.get(key, {}).get("observed", {})
    if observed.get("steps", 0) > 0 and observed.get("episodes", 0) > 0:
        return Calibration(observed["train_s"] / observed["steps"],
                           observed["eval_job_s"] / observed["episodes"], 0.0, "observed")
    step, episode = _kin(cache, key)
    if step is not None and episode is not None:
        return Calibration(step, episode, 0.0, "kin")
    probe = _probe(suite, task, config, threads, cache.get(key, {}), key, measure)
    if step is None and episode is None:
        return probe
    return Calibration(probe.step_seconds if step is None else step,  # labelled as the probe
                       probe.episode_seconds if episode is None else episode, probe.load,
                       probe.source)


def _kin(cache: dict[str, Any], key: str) -> tuple[float | None, float | None]:
    """Seconds per training step and per evaluation episode from finished trials of kin kinds
    (module docstring); None for a figure no such trial gives."""
    suite, task, sizes, *machine = json.loads(key)
    train_s, steps = 0.0, 0
    episodes: dict[bool, list[float]] = {True: [0.0, 0], False: [0.0, 0]}  # same task or not
    for other, entry in cache.items():
        observed = entry.get("observed")
        other_suite, other_task, other_sizes, *other_machine = json.loads(other)
        if not observed or other_suite != suite or other_machine != machine:
            continue
        if other_sizes == sizes:  # the same network and batch on another task
            train_s += observed["train_s"]
            steps += observed["steps"]
        if other_sizes["obs"] == sizes["obs"]:
            share = episodes[other_task == task]
            share[0] += observed["eval_job_s"]
            share[1] += observed["episodes"]
    seconds, count = episodes[True] if episodes[True][1] else episodes[False]
    return train_s / steps if steps else None, seconds / count if count else None


def _probe(suite: Suite, task: str, config: TrainConfig, threads: int, entry: dict[str, Any],
           key: str, measure: bool) -> Calibration:
    """The kind's probe: cached in ``entry``, else measured now (if ``measure``) and cached
    under ``key``. A ResNet-50 probe starts from random weights: a step costs the same as
    from ImageNet's, and a plan needs no weights file."""
    if all(name in entry for name in _PROBE):
        return Calibration(entry["step_seconds"], entry["episode_seconds"], entry["load"],
                           "cached")
    if not measure:
        raise NotCalibrated(key)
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
        segments = probe_segments(config)
        trainer = Trainer.create(config.replace(eval_episodes=0, steps=10**6, pretrained=False,
                                                batch_size=segments), dataset, device="cpu")
        step = _time(trainer.train_step, minimum=3, seconds=1.0) * config.batch_size / segments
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
    with _locked_cache() as cache:
        cache.setdefault(key, {}).update({name: getattr(measured, name) for name in _PROBE})
    return measured


def record_trial(suite: Suite, task: str, config: TrainConfig, threads: int, *,
                 train_seconds: float, steps: int, eval_seconds: float, episodes: int,
                 eval_jobs: int) -> None:
    """Adds a finished trial's own seconds (this attempt's: ``steps`` training steps,
    ``episodes`` evaluation episodes played in ``eval_jobs`` jobs at once) to its kind's figures
    in this machine's cache, which ``calibrate`` prefers to a probe from then on."""
    if steps <= 0:
        return
    with _locked_cache() as cache:
        observed = cache.setdefault(_key(suite, task, config, threads), {}).setdefault(
            "observed", {"trials": 0, "train_s": 0.0, "steps": 0, "eval_job_s": 0.0,
                         "episodes": 0})
        observed["trials"] += 1
        observed["train_s"] += train_seconds
        observed["steps"] += steps
        observed["eval_job_s"] += eval_seconds * eval_jobs
        observed["episodes"] += episodes


@dataclass
class Estimate:
    trials: int
    parallel: int
    train_s: float
    eval_s: float
    start_s: float
    sources: dict[str, int]  # trials per calibration source (Calibration.source)
    max_load: float = 0.0  # the busiest probe's load average
    sweep_trial_s: dict[str, float] = field(default_factory=dict)  # experiment -> its trials' s

    @property
    def wall_s(self) -> float:
        return (self.train_s + self.eval_s + self.start_s) / self.parallel

    def sweep_wall(self, experiment: str) -> str:
        """One sweep's share of the wall time (its trials, as many at a time as for all)."""
        return hours_text(self.sweep_trial_s.get(experiment, 0.0) / self.parallel)

    def summary(self) -> str:
        counts = {name: self.sources.get(name, 0)
                  for name in ("observed", "kin", "cached", "measured")}
        probes = counts["cached"] + counts["measured"]
        cpus = os.cpu_count() or 1
        return (f"estimated wall time on this machine: {hours_text(self.wall_s)} ({self.trials} trials, "
                f"{self.parallel} at a time; trial time {hours_text(self.train_s)} training, "
                f"{hours_text(self.eval_s)} evaluation, {hours_text(self.start_s)} start-up at "
                f"{TRIAL_START_S:g} s a trial); calibration of the trials: {counts['observed']} "
                f"from finished trials of their kind, {counts['kin']} of kin kinds, "
                f"{counts['cached']} from cached probes, "
                f"{counts['measured']} probed now (cache {_cache_path()})"
                + (". A probe counts evaluation episodes to their time limit: an upper bound "
                   "for tasks that end at success" if probes else "")
                + (f". Probed while the machine was busy (load average up to "
                   f"{self.max_load:.1f} on {cpus} CPUs): the estimate is high; delete the "
                   f"probes from the cache and rerun on an idle machine"
                   if probes and self.max_load > cpus else ""))


def trials_at_a_time(num_cpus: int | None, cpus_per_trial: int, eval_workers: int) -> int:
    """How many trials run at once on ``num_cpus`` CPUs (default: this machine's)."""
    cpus = num_cpus or os.cpu_count() or 1
    return max(1, cpus // (cpus_per_trial + eval_workers))


def estimate_plans(plans: Sequence[SweepPlan], *, cpus_per_trial: int, eval_workers: int,
                   num_cpus: int | None, measure: bool = True) -> Estimate:
    """The plans' wall time on ``num_cpus`` CPUs (default: this machine's); not ``measure``:
    ``NotCalibrated`` where a trial kind would need a probe (``calibrate``)."""
    threads = cpus_per_trial + eval_workers
    estimate = Estimate(trials=0, parallel=trials_at_a_time(num_cpus, cpus_per_trial, eval_workers),
                        train_s=0.0, eval_s=0.0, start_s=0.0, sources={})
    for plan in plans:
        for trial in plan.trials:
            config = trial.config(plan.suite)
            calibration = calibrate(plan.suite.for_obs(config.obs).with_options(config),
                                    trial.task, config, threads, measure)
            estimate.sources[calibration.source] = estimate.sources.get(calibration.source, 0) + 1
            estimate.max_load = max(estimate.max_load, calibration.load)
            interval = max(1, config.eval_every or config.steps)
            evaluations = math.ceil(config.steps / interval) if config.eval_episodes else 0
            train_s = config.steps * calibration.step_seconds
            eval_s = (evaluations * config.eval_episodes * calibration.episode_seconds
                      / (1 + eval_workers))
            estimate.trials += 1
            estimate.train_s += train_s
            estimate.eval_s += eval_s
            estimate.start_s += TRIAL_START_S
            estimate.sweep_trial_s[plan.experiment] = (
                estimate.sweep_trial_s.get(plan.experiment, 0.0) + train_s + eval_s + TRIAL_START_S)
    return estimate


def probe_segments(config: TrainConfig) -> int:
    """The segments a probe's training step takes: the config's, but for images at most what
    ``_PROBE_IMAGES`` frames make (one segment at least)."""
    if config.obs != "image":
        return config.batch_size
    return max(1, min(config.batch_size, _PROBE_IMAGES // config.k))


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
    return json.dumps([suite.name, task, sizes, threads, torch.__version__, _machine()],
                      sort_keys=True, default=str)


@functools.cache
def _machine(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """This machine as the cache tells machines apart: architecture, CPU and CPU count. The CPU
    is read from ``/proc/cpuinfo`` where there is one (host names do not tell machines apart:
    every VM this project's campaign ran on was named ``vm``), else from ``platform``."""
    try:
        cpu = cpu_model(cpuinfo.read_text())
    except OSError:
        cpu = ""
    return f"{platform.machine()}-{cpu or platform.processor() or platform.node()}-{os.cpu_count()}"


def cpu_model(cpuinfo: str) -> str:
    """The first CPU's model name, family and model number in ``/proc/cpuinfo``'s text
    (``AMD EPYC family 25 model 1``: one model name can cover CPU generations); "" if none."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            break  # the end of the first processor's block
        name, _, value = line.partition(":")
        fields.setdefault(name.strip(), value.strip())
    if not fields.get("model name"):
        return ""
    numbers = [f"{label} {fields[key]}" for key, label in (("cpu family", "family"),
                                                         ("model", "model")) if fields.get(key)]
    return " ".join([fields["model name"], *numbers])


def _cache_path() -> Path:
    """``$PREFORL_CACHE/calibration.json`` (default ``~/.cache/preforl``)."""
    root = os.environ.get("PREFORL_CACHE") or Path.home() / ".cache" / "preforl"
    return Path(root) / "calibration.json"


def _read_cache() -> dict[str, Any]:
    try:
        return dict(json.loads(_cache_path().read_text()))
    except (OSError, ValueError):
        return {}


@contextlib.contextmanager
def _locked_cache() -> Iterator[dict[str, Any]]:
    """The cache to update in place, written back (atomically) under an inter-process lock:
    trials that end at the same moment add to it without losing each other's figures."""
    path = _cache_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    with filelock.FileLock(path.with_name(path.name + ".lock"), timeout=60):
        cache = _read_cache()
        yield cache
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(cache, indent=1) + "\n")
        tmp.replace(path)


def hours_text(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.0f} s"
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"
