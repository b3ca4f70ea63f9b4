"""The evaluation envs a process keeps idle between evaluation jobs, by factory, for its next
jobs: a trial evaluates every eval_every steps and a Ray worker runs one job after another, and
building the envs is much of a short evaluation (benchmarks/evaluate.py measures how much).

Every episode starts with reset(seed=...), so a reused env plays the episode a new one would
(tests/test_evaluate.py). The pool holds the envs of the ``POOLED_FACTORIES`` most recently
used factories at most, which bounds the memory idle envs hold; envs that render (image
observations, where rendering is most of the time anyway) are not kept.
"""

from __future__ import annotations

import atexit
import pickle
from collections import OrderedDict
from collections.abc import Callable

import gymnasium as gym

__all__ = ["POOLED_FACTORIES", "borrow_envs", "close_envs", "close_idle_envs", "idle_env_keys",
           "keep_idle"]

# Idle envs by factory (the factory's pickle), most recently used last.
_IDLE_ENVS: OrderedDict[bytes, list[gym.Env]] = OrderedDict()
POOLED_FACTORIES = 2


def borrow_envs(make_env: Callable[[], gym.Env], count: int) -> tuple[bytes | None, list[gym.Env]]:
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
        close_envs(envs)
        raise
    return key, envs


def keep_idle(key: bytes, envs: list[gym.Env]) -> None:
    """Keeps the envs borrowed under ``key`` for the next job (evicting the least recently
    used factory's beyond ``POOLED_FACTORIES``), or closes them if they render."""
    if any(env.render_mode is not None for env in envs):
        close_envs(envs)  # their GL contexts would outlive MuJoCo's EGL, shut down at exit before us
        return
    _IDLE_ENVS[key] = envs
    while len(_IDLE_ENVS) > POOLED_FACTORIES:
        close_envs(_IDLE_ENVS.popitem(last=False)[1])


def idle_env_keys() -> list[bytes]:
    """The pool keys (factory pickles) of the factories whose envs are kept idle, least
    recently used first."""
    return list(_IDLE_ENVS)


def close_idle_envs() -> None:
    """Closes the envs kept between jobs (also done at exit)."""
    while _IDLE_ENVS:
        close_envs(_IDLE_ENVS.popitem()[1])


atexit.register(close_idle_envs)


def close_envs(envs: list[gym.Env]) -> None:
    for env in envs:
        env.close()
