"""Offscreen RGB rendering of MuJoCo environments as observations (image-based MetaWorld).

Frames are uint8 (H, W, 3), rows top to bottom: MuJoCo's offscreen buffer comes bottom-up, so
each frame is flipped vertically. Rendering is headless through EGL: MuJoCo picks its GL
backend from ``MUJOCO_GL`` when a renderer is created, so ``enable_egl`` sets it (unless the
user chose one) right before an env that renders is made, and not at import. Mesa's software
EGL renders on the CPU, slowly (docs/benchmarks.md, "Rendering"). A renderer garbage-collected at
interpreter exit, after EGL is torn down, prints EGL errors: envs that render must be closed
(``env.close()`` frees the GL context), which every user here does in a ``finally``.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np

if TYPE_CHECKING:
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

__all__ = ["IMAGE_SIZE", "RenderedObservation", "enable_egl", "frame", "frame_space"]

IMAGE_SIZE = 84  # the paper's 84x84 RGB observations (section 4, MetaWorld)


def enable_egl() -> None:
    """Headless rendering unless ``MUJOCO_GL`` already names a backend (e.g. osmesa)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def frame_space(height: int = IMAGE_SIZE, width: int = IMAGE_SIZE) -> gym.spaces.Box:
    """The space of uint8 (H, W, 3) RGB frames."""
    return gym.spaces.Box(0, 255, (height, width, 3), np.uint8)


def frame(env: gym.Env) -> np.ndarray:
    """The env's current RGB frame, uint8 (H, W, 3), top row first."""
    return np.ascontiguousarray(cast(np.ndarray, env.render())[::-1])


class RenderedObservation(gym.ObservationWrapper):
    """Replaces the observation with the rendered frame (the env must render ``rgb_array``)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        unwrapped = cast("MujocoEnv", env.unwrapped)  # MetaWorld's envs are MuJoCo envs
        self.observation_space = frame_space(unwrapped.height, unwrapped.width)

    def observation(self, observation: Any) -> np.ndarray:
        return frame(self.env)
