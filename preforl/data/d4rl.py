"""What the published-data suites share (Adroit, Sparse-MuJoCo, AntMaze; paper section 4 and
appendix H): evaluation on the dataset's own environment, evaluation seeds, cached metadata.

Environment. ``env_constructor(dataset_id, fallback_env_id)`` returns a picklable zero-argument
constructor (``functools.partial(make_env, spec_json)``), so evaluation jobs can be shipped to
Ray workers. The spec is the dataset's ``eval_env_spec`` (Minari's evaluation environment, e.g.
AntMaze with a fixed start and goal), else its ``env_spec`` (the environment that generated or
replayed the data), else ``fallback_env_id`` from the registry with its default arguments.
Goal environments (Dict observations: AntMaze) are wrapped by ``FlatGoalObservation`` so that
evaluation sees the vector the data was flattened to (``minari_store.flatten_observations``:
``observation``, then ``desired_goal``).

Seeds. The reset seeds of the published datasets are not recorded, so evaluation seeds only
need to be fixed and disjoint across run seeds: ``EVAL_SEED_BASE + seed*SEED_BLOCK + i`` (the
same scheme as the MetaWorld suite).

Metadata. ``dataset_metadata(dataset_id)`` reads a local dataset's Minari metadata once per
version of its ``metadata.json`` (the cache key is the file's path and modification time, so a
different ``MINARI_DATASETS_PATH`` or a replaced dataset is re-read).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from preforl.data import robotics  # noqa: F401  (registers the envs)
from preforl.data.minari_store import dataset_path, flatten_observations, missing_dataset_error
from preforl.data.seeds import eval_seeds as eval_seeds  # re-exported: the shared range
from preforl.errors import DatasetError

__all__ = ["FlatGoalObservation", "dataset_metadata", "env_constructor", "eval_seeds",
           "eval_spec_json", "make_env", "metadata_version", "normalized_score",
           "reference_scores", "stored_spec_json"]


def _metadata_file(dataset_id: str) -> Path:
    return dataset_path(dataset_id) / "data" / "metadata.json"


@functools.lru_cache(maxsize=64)
def _read_metadata(path: str, mtime_ns: int) -> dict[str, Any]:
    with open(path) as handle:
        return cast(dict[str, Any], json.load(handle))


def metadata_version(dataset_id: str, missing_hint: str | None = None) -> tuple[str, int]:
    """(path, modification time) of local dataset ``dataset_id``'s ``metadata.json``: the key of
    what is cached from a dataset, so a different ``MINARI_DATASETS_PATH`` or a replaced dataset
    is read again. A missing dataset raises the error naming how to make it."""
    path = _metadata_file(dataset_id)
    try:
        return str(path), path.stat().st_mtime_ns
    except FileNotFoundError:
        raise missing_dataset_error(dataset_id, missing_hint) from None


def dataset_metadata(dataset_id: str, missing_hint: str | None = None) -> dict[str, Any]:
    """The Minari metadata of local dataset ``dataset_id`` (cached, see the module docstring)."""
    return _read_metadata(*metadata_version(dataset_id, missing_hint))


def _spec_json(text: str) -> str:
    """A stored spec as JSON that this gymnasium reads (Minari's gymnasium 1.0 compatibility)."""
    for old in ('"order_enforce": true,', '"apply_api_compatibility": false,',
                '"autoreset": false, '):
        text = text.replace(old, "")
    EnvSpec.from_json(text)  # fails here, not in a worker, if it does not parse
    return text


def stored_spec_json(dataset_id: str) -> str | None:
    """The env spec ``dataset_id`` records for evaluation, as JSON: its ``eval_env_spec``, else
    its ``env_spec`` (what Minari's ``recover_environment(eval_env=True)`` makes); None if it
    records neither."""
    metadata = dataset_metadata(dataset_id)
    for key in ("eval_env_spec", "env_spec"):
        if isinstance(metadata.get(key), str) and metadata[key]:
            return _spec_json(metadata[key])
    return None


def eval_spec_json(dataset_id: str, fallback_env_id: str) -> str:
    """The env spec evaluation uses for ``dataset_id`` (see the module docstring), as JSON."""
    return stored_spec_json(dataset_id) or gym.spec(fallback_env_id).to_json()


class FlatGoalObservation(gym.ObservationWrapper):
    """Dict goal observations -> one float vector, in ``flatten_observations`` order."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict):
            raise TypeError(f"FlatGoalObservation needs a Dict observation space, got {space}")
        boxes = cast(dict[str, gym.spaces.Box], space.spaces)  # goal envs: a Dict of Boxes
        low = flatten_observations({k: s.low for k, s in boxes.items()})
        high = flatten_observations({k: s.high for k, s in boxes.items()})
        self.observation_space = gym.spaces.Box(low.astype(np.float64), high.astype(np.float64),
                                                dtype=np.float64)

    def observation(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        return flatten_observations(observation).astype(np.float64)


def make_env(spec_json: str, **kwargs: Any) -> gym.Env:
    """The environment of ``spec_json`` (goal envs flattened); ``kwargs`` override its args."""
    env = gym.make(EnvSpec.from_json(spec_json), **kwargs)
    if isinstance(env.observation_space, gym.spaces.Dict):
        env = FlatGoalObservation(env)
    return env


def env_constructor(dataset_id: str, fallback_env_id: str, **kwargs: Any
                    ) -> functools.partial[gym.Env]:
    """A picklable zero-argument constructor of ``dataset_id``'s evaluation environment."""
    return functools.partial(make_env, eval_spec_json(dataset_id, fallback_env_id), **kwargs)


def normalized_score(returns: Any, low: float, high: float) -> float:
    """D4RL's normalized score of the mean return: 100 * (mean - low) / (high - low)."""
    return float(100.0 * (np.mean(returns) - low) / (high - low))


def reference_scores(dataset_id: str, fallback: tuple[float, float]) -> tuple[float, float]:
    """(min, max) for the D4RL normalized score: the dataset's ``ref_min_score`` and
    ``ref_max_score`` when it has both, else ``fallback`` (D4RL's published constants)."""
    metadata = dataset_metadata(dataset_id)
    low, high = metadata.get("ref_min_score"), metadata.get("ref_max_score")
    if low is None or high is None:
        return fallback
    low, high = float(np.asarray(low).ravel()[0]), float(np.asarray(high).ravel()[0])
    if not high > low:
        raise DatasetError(f"dataset {dataset_id!r} has ref_max_score {high} <= ref_min_score "
                           f"{low}; fix its metadata or remove the two keys to use D4RL's")
    return low, high
