"""Rollout evaluation: N episodes on a batch of environments stepped in lockstep, with one
batched policy call per step, behind an executor protocol so episodes can be fanned out.

An ``EvalJob`` is plain data (a picklable env factory, the policy's weights, the episode
seeds), so any executor that can ship a function and its argument can run it: the local one
here runs jobs in-process; the sweep service's Ray executor runs them as Ray tasks. A process
keeps the envs of its last jobs for the next ones (``_IDLE_ENVS``).
"""

from __future__ import annotations

import atexit
import dataclasses
import pickle
from collections import OrderedDict
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch

from preforl.policy import MLPPolicy, as_observations


@dataclass(frozen=True)
class EpisodeRecord:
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
    precision: str = "fp32"  # "bf16": the MLP may run with bf16 weights (see InferenceMLP)
    device: str = "cpu"  # where the policy runs (the executor's choice); envs step on the CPU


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
    process, on the CPU); records come back in seed order."""
    snapshot = PolicySnapshot.of(policy)
    chunks = [tuple(int(s) for s in chunk) for chunk in np.array_split(np.asarray(seeds), jobs)
              if len(chunk)]
    batch = [EvalJob(make_env, snapshot, chunk, num_envs, stop_on_success, precision=precision)
             for chunk in chunks]
    results = (executor or LocalExecutor()).map(run_episodes, batch)
    return [record for records in results for record in records]


def run_episodes(job: EvalJob) -> list[EpisodeRecord]:
    """Plays ``job.seeds`` on up to ``job.num_envs`` envs at once; a finished env is reset
    with the next seed, so the policy always sees a full batch while seeds remain.

    The policy runs with ``job.policy_threads`` torch threads (restored afterwards): batches of
    a few observations gain little from more, and on a shared machine idle intra-op threads
    wait for busy cores (a 1024x3 MLP call went from ~1 ms to ~30 ms with 2 threads on 2 busy
    cores). Parallelism across episodes comes from jobs (one per Ray task)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(job.policy_threads)
    try:
        return _run_episodes(job)
    finally:
        torch.set_num_threads(threads)


def _run_episodes(job: EvalJob) -> list[EpisodeRecord]:
    pending = list(job.seeds)
    env_count = min(job.num_envs, len(pending))
    device = torch.device(job.device)
    policy = _inference_layout(job.policy.build(), job.precision, env_count, device)
    key, pooled = _borrow_envs(job.make_env, env_count)
    envs = pooled[:env_count]
    finished = False
    slots: list[dict[str, Any] | None] = [None] * len(envs)
    observations: list[np.ndarray | None] = [None] * len(envs)
    records: dict[int, EpisodeRecord] = {}
    order = {seed: i for i, seed in enumerate(job.seeds)}
    try:
        for i, env in enumerate(envs):
            slots[i], observations[i] = _start(env, pending.pop(0))
        while any(slot is not None for slot in slots):
            active = [i for i, slot in enumerate(slots) if slot is not None]
            batch = as_observations(np.stack([observations[i] for i in active])).to(device)
            with torch.no_grad(), _autocast(device, job.precision):
                actions = policy.act(batch).cpu().numpy()
            for i, action in zip(active, actions, strict=True):
                slot = slots[i]
                assert slot is not None
                obs, reward, terminated, truncated, info = envs[i].step(action)
                slot["return"] += float(reward)
                slot["length"] += 1
                slot["success"] = slot["success"] or bool(info.get("success", False))
                observations[i] = obs
                if terminated or truncated or (job.stop_on_success and slot["success"]):
                    records[slot["seed"]] = EpisodeRecord(slot["seed"], slot["return"],
                                                          slot["success"], slot["length"])
                    slots[i], observations[i] = (_start(envs[i], pending.pop(0)) if pending
                                                 else (None, None))
        finished = True
    finally:
        if finished and key is not None:
            _keep_idle(key, pooled)
        else:  # a failed job's envs may be mid-episode or broken
            _close(pooled)
    return sorted(records.values(), key=lambda record: order[record.seed])


# Envs kept between evaluation jobs in this process, by factory, most recent last: a trial
# evaluates every eval_every steps and a Ray worker runs one job after another, and building
# the envs is much of a short evaluation (benchmarks/evaluate.py: Maze2D x25 ~50%, Hopper x50
# ~10%; a MetaWorld env takes ~0.16 s). Every episode starts with reset(seed=...), so a reused
# env plays the episode a new one would (tests/test_evaluate.py). The pool holds the envs of
# ``POOLED_FACTORIES`` factories at most (a few hundred MiB for 25 Maze2D or 10 MetaWorld envs);
# envs that render (image observations, where rendering is most of the time anyway) are not kept.
_IDLE_ENVS: OrderedDict[bytes, list[gym.Env]] = OrderedDict()
POOLED_FACTORIES = 2


def _borrow_envs(make_env: Callable[[], gym.Env], count: int) -> tuple[bytes | None, list[gym.Env]]:
    """(pool key, at least ``count`` envs): this factory's idle envs, and new ones if short.
    The key is the factory's pickle; one that does not pickle is not pooled (key None)."""
    try:
        key = pickle.dumps(make_env)
    except (pickle.PicklingError, AttributeError, TypeError):
        key = None
    envs = _IDLE_ENVS.pop(key, []) if key is not None else []
    try:
        while len(envs) < count:
            envs.append(make_env())
    except BaseException:
        _close(envs)
        raise
    return key, envs


def _keep_idle(key: bytes, envs: list[gym.Env]) -> None:
    if any(env.render_mode is not None for env in envs):
        _close(envs)  # their GL contexts would outlive MuJoCo's EGL, shut down at exit before us
        return
    _IDLE_ENVS[key] = envs
    while len(_IDLE_ENVS) > POOLED_FACTORIES:
        _close(_IDLE_ENVS.popitem(last=False)[1])


def close_idle_envs() -> None:
    """Closes the envs kept between jobs (also done at exit)."""
    while _IDLE_ENVS:
        _close(_IDLE_ENVS.popitem()[1])


atexit.register(close_idle_envs)


def _close(envs: list[gym.Env]) -> None:
    for env in envs:
        env.close()


def _inference_layout(policy: MLPPolicy, precision: str, batch_size: int,
                      device: str | torch.device = "cpu") -> MLPPolicy:
    """The evaluated policy (same values up to rounding). On the CPU its MLP becomes an
    ``InferenceMLP``; the encoder, the action squashing and the returned actions stay fp32. On
    an accelerator it is the module as it trained, moved there (one batched call costs a few
    kernel launches, and a bf16 policy runs under autocast as in training)."""
    if torch.device(device).type != "cpu":
        return policy.to(device)
    policy.net = InferenceMLP(policy.net, precision, batch_size)
    return policy


def _autocast(device: torch.device, precision: str) -> AbstractContextManager[Any]:
    """bf16 autocast for a bf16 policy on an accelerator (on the CPU ``InferenceMLP`` casts)."""
    if device.type != "cpu" and precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


class InferenceMLP(torch.nn.Module):
    """``MLPPolicy.net`` ((Linear, ReLU)*n, Linear) for small-batch CPU inference: one kernel
    call per layer and little else, since at evaluation's batch sizes (10-50 rows) a call's
    fixed cost is a large part of the MLP's time. A layer of at least ``WIDE`` weights gets its
    weight reordered once, up front, into the blocked layout its GEMM kernel reads (a plain
    weight is repacked on every call); ``batch_size`` is the row count the layout is picked for,
    any other count gives the same results.

    ``precision="bf16"`` (a policy trained under bf16 autocast, whose matmuls were computed in
    bf16), where oneDNN has bf16 kernels and the widest layer has at least ``WIDE`` weights:
    every layer is a prepacked bf16 oneDNN matmul with the ReLU fused. Otherwise fp32: MKL's
    prepacked GEMM for wide layers, ``addmm`` on row-major (in, out) weights for the others
    (faster than on transposed (out, in) ones), the ReLU in place.

    Measured (benchmarks/evaluate.py and in HalfCheetah's evaluation, one thread): 1024x3 at 50
    rows, bf16 ~0.65 ms a call, fp32 ~1.5 ms prepacked (~1.9 ms not); at 256x3 fp32 ~0.15 ms
    against bf16 ~0.35 ms (small bf16 calls cost more than their matmuls); 512 wide is where
    they cross, and where MKL's prepacking starts to pay."""

    WIDE = 512 * 512

    def __init__(self, net: torch.nn.Sequential, precision: str, batch_size: int) -> None:
        super().__init__()
        linears = [layer for layer in net if isinstance(layer, torch.nn.Linear)]
        self.bf16 = (precision == "bf16" and bf16_kernels_available()
                     and max(layer.weight.numel() for layer in linears) >= self.WIDE)
        last = len(linears) - 1
        self.layers = [self._layer(layer.weight.detach().float(), layer.bias.detach().float(),
                                   batch_size, relu=index < last)
                       for index, layer in enumerate(linears)]

    def _layer(self, weight: torch.Tensor, bias: torch.Tensor, batch_size: int,
               relu: bool) -> Callable[[torch.Tensor], torch.Tensor]:
        if self.bf16:
            return PackedBf16Layer(weight, bias, batch_size, relu)
        if weight.numel() >= self.WIDE and torch.backends.mkl.is_available():
            return PackedFp32Layer(weight, bias, batch_size, relu)
        return RowMajorLayer(weight, bias, relu)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(rows, in) -> (rows, out), fp32 in and out."""
        if self.bf16:
            x = x.bfloat16()
        for layer in self.layers:
            x = layer(x)
        return x.float()


class PackedBf16Layer:
    """Linear (+ ReLU) as oneDNN's bf16 matmul on a prepacked weight, the ReLU fused."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, batch_size: int,
                 relu: bool) -> None:
        self.weight = torch.ops.mkldnn._reorder_linear_weight(weight.bfloat16(), batch_size)
        self.bias = bias.bfloat16()
        self.activation = "relu" if relu else "none"

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.mkldnn._linear_pointwise(x, self.weight, self.bias, self.activation,
                                                  [], "")


class PackedFp32Layer:
    """Linear (+ ReLU) as MKL's fp32 GEMM on a prepacked weight."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, batch_size: int,
                 relu: bool) -> None:
        self.packed = torch.ops.mkl._mkl_reorder_linear_weight(weight, batch_size)
        self.weight, self.bias, self.batch_size, self.relu = weight, bias, batch_size, relu

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.ops.mkl._mkl_linear(x, self.packed, self.weight, self.bias, self.batch_size)
        return x.relu_() if self.relu else x


class RowMajorLayer:
    """Linear (+ ReLU) as ``addmm`` on the weight stored row-major as (in, out)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, relu: bool) -> None:
        self.weight, self.bias, self.relu = weight.t().contiguous(), bias, relu

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.addmm(self.bias, x, self.weight)
        return x.relu_() if self.relu else x


def bf16_kernels_available() -> bool:
    """Whether this CPU's oneDNN has bf16 matmul kernels (AVX-512 BF16 or AMX)."""
    return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def _start(env: gym.Env, seed: int) -> tuple[dict[str, Any], np.ndarray]:
    obs, _ = env.reset(seed=seed)
    return {"seed": seed, "return": 0.0, "length": 0, "success": False}, obs
