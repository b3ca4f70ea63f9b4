"""MetaWorld 3 (``-v3``) tasks: seeded environments and scripted-policy demonstration datasets.

Environment. ``make_env(task)`` builds ``preforl/MetaWorld-v0`` (registered here, keyword ``task``):
the task's ``-v3`` class with state observations (39-d float64, goal observable), 4-d actions in
[-1, 1], 500 steps (``TimeLimit``). Success is ``info["success"]`` at *any* step; it can fall back
to 0 after success.

Seeding. ``gym.make("Meta-World/MT1", env_name=...)`` ignores ``reset(seed=...)``: each reset picks
one of 50 task configurations (``rand_vec``) fixed at make time. Here ``reset(seed=s)`` reseeds the
env's ``np_random`` with ``np.random.default_rng(s)`` and lets ``_get_state_rand_vec`` draw
uniformly over ``_random_reset_space`` from it (MetaWorld's ``seeded_rand_vec`` path, which also
serves the rejection loops of soccer, box-close, push-wall, stick-*, pick-place-wall); the draw is
frozen again after reset. No ``reset_model`` of the 16 tasks uses other randomness, and the
scripted policies are deterministic, so a scripted rollout is a function of ``s`` alone (the
previous episodes and the global ``np.random`` state do not matter). ``reset()`` without a seed
continues the current generator.

Seeds. Demonstrations and evaluation use disjoint seed ranges, in blocks of ``SEED_BLOCK``:
``demo_seeds(n, base_seed)`` = ``DEMO_SEED_BASE + base_seed*SEED_BLOCK + i`` (below
``EVAL_SEED_BASE``), ``eval_seeds(n, seed)`` = ``EVAL_SEED_BASE + seed*SEED_BLOCK + i``. Datasets
collected with different seeds share no episode; evaluation never replays a demo's start.

Demonstrations. Scripted demos that stop at first success are mostly shorter than the trainer's
segment length k=100 (median steps to first success 60-130 per task). Each demo therefore runs
until first success and then ``hold_steps`` more steps (default 25) of the scripted policy, capped
at 500 steps: length = steps-to-first-success + hold_steps. Demos with no success within 500 steps
are kept with success=False (they form D-). The trainer masks segments of trajectories shorter
than k. The policy gets a copy of each observation: some scripted policies edit it in place
(door-open shifts the handle x by -0.05), which would corrupt the recorded states.

Images (``obs="image"``, the paper's Table 4 setting). The same demos (same seeds, same scripted
actions, which see the state) are rendered offscreen at 84x84 from the ``corner2`` camera after
reset and after every step (``preforl.data.rendering``). Such a dataset stores Dict observations
``{"image": uint8 (T+1, 84, 84, 3), "state": float64 (T+1, 39)}``: the image is what an image
policy sees; the state is kept for the state degrader's neighbour search and for inspection.
``make_env(task, obs="image")`` gives the evaluation env, whose observation is the same frame.

Dataset ids encode every setting that changes the data:
``metaworld/<task>/scripted-n<episodes>-s<seed>-h<hold_steps>-v0``, with ``-img84`` before
``-v0`` for images. ``collect`` caches: an id already on disk is returned without rollouts.
"""

from __future__ import annotations

import importlib.metadata
import json
import warnings
from typing import TYPE_CHECKING, Any, Literal, cast

import gymnasium as gym
import metaworld
import numpy as np
from metaworld.policies import ENV_POLICY_MAP
from tqdm.auto import tqdm

from preforl.catalog import METAWORLD_TASKS as TASKS
from preforl.data.episode_stash import EpisodeStash
from preforl.data.minari_store import (
    MinariEpisode,
    dataset_exists,
    load_trajectories,
    success_from_infos,
    write_dataset,
)
from preforl.data.rendering import IMAGE_SIZE, RenderedObservation, enable_egl, frame, frame_space
from preforl.data.seeds import EVAL_SEED_BASE, seed_block
from preforl.data.seeds import SEED_BLOCK as SEED_BLOCK  # re-exported: the shared seed ranges
from preforl.data.seeds import eval_seeds as eval_seeds
from preforl.data.trajectories import DatasetError, TrajectoryDataset

if TYPE_CHECKING:
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

__all__ = ["ENV_ID", "EVAL_SEED_BASE", "MAX_EPISODE_STEPS", "SEED_BLOCK", "SeededReset", "TASKS",
           "collect", "collect_hint", "dataset_id", "demo_seeds", "env_name", "eval_seeds", "load",
           "make_env", "make_seeded_env", "scripted_episode"]

ENV_ID = "preforl/MetaWorld-v0"
MAX_EPISODE_STEPS = 500
HOLD_STEPS = 25
DEMO_SEED_BASE = 0
CAMERA = "corner2"
RENDER_KWARGS: dict[str, Any] = {"render_mode": "rgb_array", "camera_name": CAMERA, "width": IMAGE_SIZE,
                 "height": IMAGE_SIZE}


def env_name(task: str) -> str:
    """``door-open`` -> ``door-open-v3``; unknown tasks raise ``DatasetError`` listing TASKS."""
    if task not in TASKS:
        raise DatasetError(f"unknown MetaWorld task {task!r}; valid tasks: {', '.join(TASKS)}")
    return f"{task}-v3"


class SeededReset(gym.Wrapper):
    """``reset(seed=s)`` draws the task configuration from ``np.random.default_rng(s)``."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        base = cast("SawyerXYZEnv", self.env.unwrapped)
        if seed is not None:
            base.np_random = np.random.default_rng(int(seed))
        base._freeze_rand_vec = False
        base.seeded_rand_vec = True
        try:
            return self.env.reset()
        finally:
            base._freeze_rand_vec = True  # the drawn configuration stays in _last_rand_vec


def make_seeded_env(
    task: str,
    render_mode: Literal["human", "rgb_array", "depth_array"] | None = None,
    camera_name: str | None = None,
    camera_id: int | None = None,
    width: int = 480,
    height: int = 480,
) -> gym.Env:
    """Entry point of ``preforl/MetaWorld-v0`` (no TimeLimit; ``gym.make`` adds it)."""
    # ignore: metaworld's __all__ is empty, so mypy sees none of its names as exported
    base = metaworld.ALL_V3_ENVIRONMENTS[env_name(task)](  # type: ignore[attr-defined]
        render_mode=render_mode, camera_name=camera_name, camera_id=camera_id,
        width=width, height=height,
    )
    base._partially_observable = False  # goal observable, as in MT1/MT50
    del base.sawyer_observation_space  # cached for the goal-hidden space at construction
    base.observation_space = base.sawyer_observation_space
    base._set_task_called = True
    return SeededReset(base)


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="preforl.data.metaworld:make_seeded_env",
                 max_episode_steps=MAX_EPISODE_STEPS)


def make_env(task: str, render_mode: str | None = None, obs: str = "state",
             **kwargs: Any) -> gym.Env:
    """A seeded MetaWorld env for ``task`` (see the module docstring); ``obs="image"``
    observes 84x84 uint8 frames instead of the state. Close envs that render."""
    env_name(task)
    if obs == "image":
        return RenderedObservation(make_env(task, **RENDER_KWARGS, **kwargs))
    if obs != "state":
        raise DatasetError(f"MetaWorld observations are state or image, got {obs!r}")
    if render_mode is not None:
        enable_egl()
    return gym.make(ENV_ID, task=task, render_mode=render_mode, **kwargs)


def demo_seeds(n: int, base_seed: int = 0) -> list[int]:
    """Reset seeds of the ``n`` demonstrations of a dataset collected with ``base_seed``."""
    return seed_block(DEMO_SEED_BASE, base_seed, n, EVAL_SEED_BASE)


def scripted_episode(
    env: gym.Env, policy: Any, seed: int, hold_steps: int = HOLD_STEPS, render: bool = False
) -> MinariEpisode:
    """One scripted demo: until first success + ``hold_steps`` steps, at most the time limit.
    ``render``: also record each state's frame (observations ``{"image", "state"}``)."""
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    frames = [frame(env)] if render else []
    infos: dict[str, list[Any]] = {}
    stop_at = None
    action_space = cast(gym.spaces.Box, env.action_space)
    low, high = action_space.low, action_space.high
    while True:
        # copy: some scripted policies edit the observation in place (door-open: pos[0] -= 0.05)
        action = np.clip(policy.get_action(obs.copy()), low, high).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        if render:
            frames.append(frame(env))
        actions.append(action)
        rewards.append(float(reward))
        for key, value in info.items():
            infos.setdefault(key, []).append(value)
        if stop_at is None and info["success"]:
            stop_at = len(actions) + hold_steps
        done = stop_at is not None and len(actions) >= stop_at
        terms.append(bool(terminated))
        truncs.append(bool(truncated) or (done and not terminated))
        if terminated or truncated or done:
            break
    info_arrays = {k: np.asarray(v, dtype=bool if k == "success" else None)
                   for k, v in infos.items()}
    states = np.asarray(observations)
    recorded: Any = {"image": np.stack(frames), "state": states} if render else states
    return MinariEpisode(recorded, np.asarray(actions), np.asarray(rewards),
                         np.asarray(terms), np.asarray(truncs), info_arrays, seed)


def dataset_id(task: str, episodes: int = 50, seed: int = 0, hold_steps: int = HOLD_STEPS,
               obs: str = "state") -> str:
    env_name(task)
    images = f"-img{IMAGE_SIZE}" if obs == "image" else ""
    return f"metaworld/{task}/scripted-n{episodes}-s{seed}-h{hold_steps}{images}-v0"


def collect_hint(task: str, episodes: int = 50, seed: int = 0,
                 hold_steps: int = HOLD_STEPS, obs: str = "state") -> str:
    """The command that creates ``dataset_id(task, episodes, seed, hold_steps, obs)``."""
    hint = f"python -m preforl collect --suite metaworld --task {task} --episodes {episodes}"
    if obs != "state":
        hint += f" --obs {obs}"
    if seed != 0 or hold_steps != HOLD_STEPS:
        hint += (f" (or in Python: preforl.data.metaworld.collect({task!r}, {episodes}, "
                 f"seed={seed}, hold_steps={hold_steps}, obs={obs!r}))")
    return hint


def collect(
    task: str,
    episodes: int = 50,
    *,
    seed: int = 0,
    hold_steps: int = HOLD_STEPS,
    progress: bool = True,
    obs: str = "state",
) -> str:
    """Collects scripted demos as a Minari dataset (cached) and returns its id; ``obs="image"``
    also records 84x84 frames (slow on a CPU: docs/benchmarks.md, "Rendering"). Finished
    demos are stashed as they come (``EpisodeStash``): a stopped collect resumes there, and
    concurrent collects of one dataset (trials of a task starting together) share the demos
    between them instead of each making all of them."""
    name = env_name(task)
    if episodes < 1 or hold_steps < 0:
        raise ValueError(f"need episodes >= 1 and hold_steps >= 0, got {episodes}, {hold_steps}")
    did = dataset_id(task, episodes, seed, hold_steps, obs)
    if dataset_exists(did):
        return did
    seeds = demo_seeds(episodes, seed)
    render = obs == "image"
    env_kwargs: dict[str, Any] = {"task": task, **(RENDER_KWARGS if render else {})}
    env = make_env(**env_kwargs)
    observation_space = env.observation_space
    if render:
        observation_space = gym.spaces.Dict({"image": frame_space(), "state": observation_space})
    # ignore: mypy types the map's values as the abstract Policy; each is a concrete policy
    policy = ENV_POLICY_MAP[name]()  # type: ignore[abstract]
    requirements = [f"metaworld=={importlib.metadata.version('metaworld')}",
                    f"mujoco=={importlib.metadata.version('mujoco')}"]
    stash = EpisodeStash(did, {"env_kwargs": env_kwargs, "requirements": requirements})
    stash.prepare()
    try:
        with warnings.catch_warnings():  # the scripted policies warn about their gains
            warnings.filterwarnings("ignore", message="Constant.*too high")
            with tqdm(desc=f"collect {task}", unit="ep", disable=not progress,
                      total=len(seeds)) as bar:
                records = stash.gather(seeds, lambda s: scripted_episode(
                    env, policy, s, hold_steps, render), bar=bar,
                    published=lambda: dataset_exists(did))
        if records is None:  # a concurrent collect wrote the dataset
            return did
        n_success = sum(success_from_infos(r) for r in records)
        images = (f" Observations: {IMAGE_SIZE}x{IMAGE_SIZE} uint8 RGB frames (H, W, 3) of "
                  f"camera {CAMERA} ('image') and the state vector ('state')." if render else "")
        write_dataset(
            did, records, env_id=ENV_ID, env_kwargs=env_kwargs,
            observation_space=observation_space, action_space=env.action_space,
            description=(f"MetaWorld {name} demonstrations of metaworld's scripted policy, "
                         f"{episodes} episodes from reset seeds {seeds[0]}..{seeds[-1]}, recorded "
                         f"to first success + {hold_steps} steps (max {MAX_EPISODE_STEPS}); "
                         f"failed demos kept. Success = any infos['success'].{images}"),
            algorithm_name=f"metaworld.policies.ENV_POLICY_MAP[{name!r}]",
            requirements=requirements,
            extra_metadata={"task": task, "hold_steps": hold_steps, "seed": seed, "obs": obs,
                            "reset_seeds": json.dumps(seeds), "scripted_success": n_success},
        )
        stash.clear()
    finally:
        env.close()
    return did


def load(task: str, episodes: int = 50, seed: int = 0, hold_steps: int = HOLD_STEPS,
         obs: str = "state") -> TrajectoryDataset:
    """The collected dataset as a ``TrajectoryDataset`` (with ``images`` for ``obs="image"``);
    missing -> ``DatasetError`` with the command that collects it."""
    return load_trajectories(dataset_id(task, episodes, seed, hold_steps, obs), success_from_infos,
                             missing_hint=collect_hint(task, episodes, seed, hold_steps, obs))
