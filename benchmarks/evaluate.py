"""Speed of rollout evaluation (preforl.evaluate): the lockstep vectorised evaluator against a
one-env loop on the same policy, and the policy's share of evaluation time.

For each environment, the same random-weight policy (the paper's MLP, 1024x1024x1024 by default)
plays ``--episodes`` episodes three times: with a plain one-env loop (reset, then ``policy.act``
on one observation and ``env.step`` until the episode ends), and twice with
``evaluate_policy(num_envs=N)`` (one batched policy call per step for N envs): first building
its envs, then on the envs the evaluator kept from that call ("reused envs", as in a trial's
later evaluations). Episodes are full length (no early stop), so all modes step the same
episodes; the benchmark checks that reused envs give the same returns as new ones, and the one-env
loop the same as the vectorised one (in fp32; with ``--precision bf16`` it reports how far the
returns moved).

Reported per mode: episodes/s, env steps/s, and the share of wall time spent in the policy
(``MLPPolicy.act``; in the one-env loop also the observation -> tensor copy) and in the env
(``step`` and ``reset``) and in building envs (the one-env loop reuses one, built outside the
timing). The rest is the evaluator's own Python and time the process waits for a core on a
shared machine. The speed-ups are against the one-env loop.

``--profile SUITE:PROFILE`` (e.g. ``sparse-mujoco:quick``) takes the episodes, MLP and precision
of that suite's profile and its lockstep env count (``eval_envs``, at most one per episode), so
the figures are those of the suite's own evaluation; flags given as well override it.
``--device cuda`` runs the policy on a GPU in both the one-env loop and the evaluator (as
in-process evaluation on a trainer's GPU does); the policy's time then includes waiting for
the GPU's result.

    python benchmarks/evaluate.py [--envs metaworld:door-open,gym:HalfCheetah-v5]
        [--profile SUITE:PROFILE] [--episodes 20] [--num-envs 10] [--hidden 1024,1024,1024]
        [--threads 1] [--precision fp32|bf16] [--device cpu|cuda] [--json]
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from preforl.env_pool import close_idle_envs  # noqa: E402
from preforl.errors import ConfigError  # noqa: E402
from preforl.evaluate import LocalExecutor, evaluate_policy  # noqa: E402
from preforl.policy import MLPPolicy  # noqa: E402
from preforl.trainer import resolve_device  # noqa: E402

TIMERS = {"policy": 0.0, "env": 0.0, "make": 0.0}


class TimedEnv(gym.Wrapper):
    """Adds the time spent in ``step`` and ``reset`` to ``TIMERS["env"]``."""

    def step(self, action: Any) -> Any:
        start = time.perf_counter()
        try:
            return self.env.step(action)
        finally:
            TIMERS["env"] += time.perf_counter() - start

    def reset(self, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return self.env.reset(**kwargs)
        finally:
            TIMERS["env"] += time.perf_counter() - start


def make_env(name: str) -> gym.Env:
    """``metaworld:TASK`` and ``maze2d:TASK``: the suite's evaluation env; ``gym:ENV_ID``: a
    gymnasium env (goal dicts flattened, as preforl.data.d4rl does for Adroit and AntMaze)."""
    start = time.perf_counter()
    kind, _, env_id = name.partition(":")
    if kind == "metaworld":
        from preforl.data import metaworld

        env = metaworld.make_env(env_id)
    elif kind == "maze2d":
        from preforl.data import maze2d

        env = maze2d.make_eval_env(env_id)
    elif kind == "gym":
        from preforl.data import d4rl

        env = d4rl.make_env(gym.spec(env_id).to_json())
    else:
        raise SystemExit(f"--envs: {name!r} is not metaworld:TASK, maze2d:TASK or gym:ENV_ID")
    TIMERS["make"] += time.perf_counter() - start
    return TimedEnv(env)


def timed_act(original):
    @functools.wraps(original)
    def act(self: MLPPolicy, obs: torch.Tensor) -> torch.Tensor:
        start = time.perf_counter()
        try:
            actions = original(self, obs)
            if actions.is_cuda:
                torch.cuda.synchronize()  # count the GPU's time, not only the launches
            return actions
        finally:
            TIMERS["policy"] += time.perf_counter() - start
    return act


def one_env_loop(policy: MLPPolicy, env: gym.Env, seeds: list[int],
                 device: torch.device) -> tuple[list[float], int]:
    returns, steps = [], 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            start = time.perf_counter()
            with torch.inference_mode():
                obs_row = torch.as_tensor(obs[None], dtype=torch.float32).to(device)
                action = policy.act(obs_row)[0].cpu().numpy()
            TIMERS["policy"] += time.perf_counter() - start
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
    return returns, steps


def bench(name: str, episodes: int, num_envs: int, hidden: tuple[int, ...], precision: str,
          device: torch.device) -> dict:
    probe = make_env(name)
    observation_space = cast(gym.spaces.Box, probe.observation_space)
    action_space = cast(gym.spaces.Box, probe.action_space)
    obs_dim, act_dim = observation_space.shape[0], action_space.shape[0]
    torch.manual_seed(0)
    policy = MLPPolicy(obs_dim, act_dim, hidden, kind="fixed_var",
                       action_low=torch.as_tensor(action_space.low),
                       action_high=torch.as_tensor(action_space.high)).eval()
    seeds = list(range(1_000_000, 1_000_000 + episodes))
    result: dict[str, Any] = {"env": name, "episodes": episodes, "num_envs": num_envs,
                              "hidden": list(hidden), "threads": torch.get_num_threads(),
                              "precision": precision, "device": str(device)}
    modes: dict[str, dict[str, Any]] = {}
    close_idle_envs()
    for mode in ("one_env", "vectorised", "vectorised_reused"):
        TIMERS.update(policy=0.0, env=0.0, make=0.0)
        start = time.perf_counter()
        if mode == "one_env":
            returns, steps = one_env_loop(policy.to(device), probe, seeds, device)
        else:
            original = MLPPolicy.act
            MLPPolicy.act = timed_act(original)  # type: ignore[method-assign]  # timed, then put back
            try:
                records = evaluate_policy(policy, functools.partial(make_env, name), seeds,
                                          executor=LocalExecutor(device), num_envs=num_envs,
                                          precision=precision)
            finally:
                MLPPolicy.act = original  # type: ignore[method-assign]  # the method patched above
            returns, steps = [r.episode_return for r in records], sum(r.length for r in records)
        wall = time.perf_counter() - start
        modes[mode] = {"episodes_per_s": episodes / wall, "steps_per_s": steps / wall,
                       "seconds": wall, "policy_share": TIMERS["policy"] / wall,
                       "env_share": TIMERS["env"] / wall, "make_share": TIMERS["make"] / wall,
                       "returns": returns}
    probe.close()
    close_idle_envs()
    assert modes["vectorised_reused"]["returns"] == modes["vectorised"]["returns"]
    if precision == "fp32":  # the same episodes (batched matmuls round differently)
        np.testing.assert_allclose(modes["vectorised"]["returns"], modes["one_env"]["returns"],
                                   rtol=1e-3, atol=1e-3)
    result["max_return_change"] = float(np.max(np.abs(np.subtract(
        modes["vectorised"]["returns"], modes["one_env"]["returns"]))))  # bf16 against fp32
    for timings in modes.values():
        del timings["returns"]
    result.update(modes)
    for mode in ("vectorised", "vectorised_reused"):
        result[mode]["speedup"] = modes[mode]["episodes_per_s"] / modes["one_env"]["episodes_per_s"]
    return result


def profile_defaults(name: str) -> dict[str, Any]:
    """Episodes, lockstep envs, MLP and precision of ``SUITE:PROFILE``'s evaluation."""
    from preforl.errors import SuiteError
    from preforl.suites import get_suite

    suite_name, _, profile = name.partition(":")
    try:
        suite = get_suite(suite_name)
        config = suite.config(profile or "quick")
    except SuiteError as error:
        raise SystemExit(f"--profile: {error}") from None
    return {"episodes": config.eval_episodes, "hidden": config.hidden,
            "precision": config.precision,
            "num_envs": min(suite.eval_envs, config.eval_episodes)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", default="metaworld:door-open,gym:HalfCheetah-v5",
                        help="comma-separated metaworld:TASK, maze2d:TASK or gym:ENV_ID")
    parser.add_argument("--profile", metavar="SUITE:PROFILE",
                        help="defaults from that suite's profile, e.g. sparse-mujoco:quick")
    parser.add_argument("--episodes", type=int, help="default 20")
    parser.add_argument("--num-envs", type=int, help="default 10")
    parser.add_argument("--hidden", type=lambda s: tuple(int(h) for h in s.split(",")),
                        help="default 1024,1024,1024")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads of the one-env loop (the evaluator's default is 1)")
    parser.add_argument("--precision", choices=("fp32", "bf16"),
                        help="the vectorised evaluator's MLP precision (the one-env loop: fp32; "
                             "default fp32)")
    parser.add_argument("--device", default="cpu", help="where the policy runs: cpu | cuda")
    parser.add_argument("--json", action="store_true", help="one JSON object on the last line")
    args = parser.parse_args()
    defaults = profile_defaults(args.profile) if args.profile else {
        "episodes": 20, "num_envs": 10, "hidden": (1024, 1024, 1024), "precision": "fp32"}
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    try:
        device = resolve_device(args.device)
    except ConfigError as error:
        raise SystemExit(f"error: {error}") from None
    torch.set_num_threads(args.threads)
    if args.profile:
        print(f"{args.profile}: {args.episodes} episodes, {args.num_envs} envs, MLP "
              f"{'x'.join(map(str, args.hidden))}, {args.precision}, policy on {args.device}")
    results = []
    for name in args.envs.split(","):
        result = bench(name, args.episodes, args.num_envs, args.hidden, args.precision, device)
        results.append(result)
        one, vec, reused = (result[mode] for mode in ("one_env", "vectorised",
                                                      "vectorised_reused"))
        print(f"{name}: one-env {one['episodes_per_s']:.2f} ep/s (policy "
              f"{100 * one['policy_share']:.0f}%, env {100 * one['env_share']:.0f}%) | "
              f"vectorised x{args.num_envs} {vec['episodes_per_s']:.2f} ep/s (policy "
              f"{100 * vec['policy_share']:.0f}%, env {100 * vec['env_share']:.0f}%, env build "
              f"{100 * vec['make_share']:.0f}%), {vec['speedup']:.2f}x | reused envs "
              f"{reused['episodes_per_s']:.2f} ep/s (policy {100 * reused['policy_share']:.0f}%, "
              f"env {100 * reused['env_share']:.0f}%), {reused['speedup']:.2f}x | "
              f"max |Δ return| {result['max_return_change']:.3g}")
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
