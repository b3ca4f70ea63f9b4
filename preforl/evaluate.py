"""Rollout evaluation: N episodes on a batch of environments stepped in lockstep, with one
batched policy call per step, behind an executor protocol so episodes can be fanned out.

An ``EvalJob`` is plain data (a picklable env factory, the policy's weights, the episode
seeds), so any executor that can ship a function and its argument can run it: the local one
here runs jobs in-process; the sweep service's Ray executor runs them as Ray tasks. A process
keeps the envs of its last jobs for the next ones (``preforl.env_pool``); how the policy runs
on the CPU or an accelerator is ``preforl.inference``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, cast

import gymnasium as gym
import numpy as np
import torch

from preforl.env_pool import borrow_envs, close_envs, keep_idle
from preforl.inference import inference_autocast, inference_layout
from preforl.policy import MLPPolicy, as_observations

__all__ = ["EpisodeRecord", "EvalJob", "Executor", "LocalExecutor", "PolicySnapshot",
           "evaluate_policy", "run_episodes"]


@dataclass(frozen=True)
class EpisodeRecord:
    """What an evaluation episode came to (a dataset's episodes are ``MinariEpisode``)."""

    seed: int
    episode_return: float
    success: bool  # the env's info["success"] at any step
    length: int


@dataclass(frozen=True)
class PolicySnapshot:
    """A CPU copy of a policy's constructor arguments and weights, cheap to pickle."""

    init_args: dict[str, Any]
    weights: dict[str, torch.Tensor]

    @classmethod
    def of(cls, policy: MLPPolicy) -> PolicySnapshot:
        weights = {name: value.detach().cpu().clone() for name, value in
                   policy.state_dict().items()}
        return cls(dict(policy.init_args), weights)

    def build(self) -> MLPPolicy:
        policy = MLPPolicy(**self.init_args)
        policy.load_state_dict(self.weights)
        return policy.eval()


@dataclass(frozen=True)
class EvalJob:
    make_env: Callable[[], gym.Env]  # picklable (a module-level function or a partial of one)
    policy: PolicySnapshot
    seeds: tuple[int, ...]
    num_envs: int = 10  # environments stepped in lockstep
    stop_on_success: bool = False  # end an episode at its first success (score is unchanged)
    policy_threads: int = 1  # torch intra-op threads while the job runs (see run_episodes)
    precision: str = "fp32"  # "bf16": the MLP may run with bf16 weights (see preforl.inference)
    device: str = "cpu"  # where the policy runs (the executor's choice); envs step on the CPU
    # The evaluation's layout (run_episodes): rows of every policy call (0: as many as the job
    # has envs) and the index of seeds[0] among the evaluation's seeds.
    policy_rows: int = 0
    first_index: int = 0


class Executor(Protocol):
    """Runs evaluation jobs and sets where each runs its policy (``EvalJob.device``): an
    executor knows which devices the processes it runs jobs in have."""

    def map(self, fn: Callable[[EvalJob], list[EpisodeRecord]],
            jobs: Sequence[EvalJob]) -> list[list[EpisodeRecord]]: ...


class LocalExecutor:
    """Runs the jobs one after another in this process, the policy on ``device`` (a trainer's
    GPU, say)."""

    def __init__(self, device: str | torch.device = "cpu") -> None:
        self.device = str(device)

    def map(self, fn: Callable[[EvalJob], list[EpisodeRecord]],
            jobs: Sequence[EvalJob]) -> list[list[EpisodeRecord]]:
        return [fn(dataclasses.replace(job, device=self.device)) for job in jobs]


def evaluate_policy(
    policy: MLPPolicy,
    make_env: Callable[[], gym.Env],
    seeds: Sequence[int],
    *,
    executor: Executor | None = None,
    jobs: int = 1,
    num_envs: int = 10,
    stop_on_success: bool = False,
    precision: str = "fp32",
) -> list[EpisodeRecord]:
    """Runs one episode per seed, split into ``jobs`` jobs for the executor (default: this
    process, on the CPU); records come back in seed order. They do not depend on ``jobs`` or
    the executor: every job calls the policy on the same ``min(num_envs, len(seeds))`` rows,
    each episode in the row of its seed's index (``run_episodes``)."""
    snapshot = PolicySnapshot.of(policy)
    chunks = [tuple(int(s) for s in chunk) for chunk in np.array_split(np.asarray(seeds), jobs)
              if len(chunk)]
    rows = min(num_envs, len(seeds))
    firsts = np.cumsum([0] + [len(chunk) for chunk in chunks[:-1]])
    batch = [EvalJob(make_env, snapshot, chunk, num_envs, stop_on_success, precision=precision,
                     policy_rows=rows, first_index=int(first))
             for chunk, first in zip(chunks, firsts, strict=True)]
    results = (executor or LocalExecutor()).map(run_episodes, batch)
    return [record for records in results for record in records]


def run_episodes(job: EvalJob) -> list[EpisodeRecord]:
    """Plays ``job.seeds`` on up to ``job.num_envs`` envs stepped in lockstep, with one batched
    policy call a step; an env whose episode ends starts the next seed of its row.

    Each call has ``job.policy_rows`` rows, and the seed of index i among the evaluation's
    seeds (``job.first_index`` + its place in the job) is always in row i mod rows; rows
    without a playing env are zeros, their actions dropped. A matmul's result for a row
    depends on the call's row count and on the row's place in it (BLAS picks kernels and
    summation orders by shape and block: on this CPU a 1-row fp32 call rounds differently
    from a 2-row one, and MKL's prepacked GEMM rounds some rows of a block differently from
    others), but not on the other rows' values. So an episode plays the same whatever job it
    is in and whenever the job's other episodes end: evaluation depends on the policy, the
    seeds and ``num_envs``, not on ``--eval-workers`` (the split into jobs), the executor or a
    retried task. The price: an env waits for its row's next seed instead of taking any
    (episodes that end early leave some envs idle at the end), and padded rows are computed.

    The policy runs with ``job.policy_threads`` torch threads (restored afterwards): batches of
    a few observations gain little from more, and on a shared machine idle intra-op threads
    wait for busy cores, which makes a call much slower. Parallelism across episodes comes from
    jobs (one per Ray task)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(job.policy_threads)
    try:
        return _run_episodes(job)
    finally:
        torch.set_num_threads(threads)


def _run_episodes(job: EvalJob) -> list[EpisodeRecord]:
    rows = job.policy_rows or min(job.num_envs, len(job.seeds))
    queues: dict[int, list[int]] = {}  # row -> its seeds, in order
    for place, seed in enumerate(job.seeds):
        queues.setdefault((job.first_index + place) % rows, []).append(seed)
    lanes = sorted(queues)  # the rows this job plays, one env each
    if len(lanes) > job.num_envs:
        raise ValueError(f"a job of {len(job.seeds)} seeds on {rows} policy rows needs "
                         f"{len(lanes)} envs, more than num_envs={job.num_envs}")
    device = torch.device(job.device)
    policy = inference_layout(job.policy.build(), job.precision, rows, device)
    key, pooled = borrow_envs(job.make_env, len(lanes))
    envs = pooled[: len(lanes)]
    finished = False
    slots: list[dict[str, Any] | None] = [None] * len(envs)
    observations: list[np.ndarray | None] = [None] * len(envs)
    records: dict[int, EpisodeRecord] = {}
    order = {seed: i for i, seed in enumerate(job.seeds)}
    try:
        for i, env in enumerate(envs):
            slots[i], observations[i] = _start(env, queues[lanes[i]].pop(0))
        batch_rows: np.ndarray | None = None
        while any(slot is not None for slot in slots):
            active = [i for i, slot in enumerate(slots) if slot is not None]
            if batch_rows is None:
                first = cast(np.ndarray, observations[active[0]])
                batch_rows = np.zeros((rows, *first.shape), first.dtype)
            batch_rows[:] = 0
            for i in active:  # an active slot's env has an observation
                batch_rows[lanes[i]] = cast(np.ndarray, observations[i])
            batch = as_observations(batch_rows).to(device)
            with torch.no_grad(), inference_autocast(device, job.precision):
                actions = policy.act(batch).cpu().numpy()
            for i in active:
                slot = slots[i]
                assert slot is not None
                obs, reward, terminated, truncated, info = envs[i].step(actions[lanes[i]])
                slot["return"] += float(reward)
                slot["length"] += 1
                slot["success"] = slot["success"] or bool(info.get("success", False))
                observations[i] = obs
                if terminated or truncated or (job.stop_on_success and slot["success"]):
                    records[slot["seed"]] = EpisodeRecord(slot["seed"], slot["return"],
                                                          slot["success"], slot["length"])
                    queue = queues[lanes[i]]
                    slots[i], observations[i] = (_start(envs[i], queue.pop(0)) if queue
                                                 else (None, None))
        finished = True
    finally:
        if finished and key is not None:
            keep_idle(key, pooled)
        else:  # a failed job's envs may be mid-episode or broken
            close_envs(pooled)
    return sorted(records.values(), key=lambda record: order[record.seed])


def _start(env: gym.Env, seed: int) -> tuple[dict[str, Any], np.ndarray]:
    obs, _ = env.reset(seed=seed)
    return {"seed": seed, "return": 0.0, "length": 0, "success": False}, obs
