"""Minari I/O for every suite: atomic, cached writing and loading into a ``TrajectoryDataset``.

On-disk layout (what ``write_dataset`` writes and ``load_trajectories`` expects) is Minari's:
per episode T+1 ``observations`` (the final one included), T ``actions``, ``rewards``,
``terminations`` and ``truncations``. ``infos`` holds one entry per *step*: ``infos[k][t]`` is
the info returned by the step that applied ``actions[t]`` (Minari's ``DataCollector`` also
prepends the reset info; success rules here only use ``any``, so both layouts load alike).

Writing is atomic: the dataset is built with ``minari.create_dataset_from_buffers`` under a hidden
temporary datasets root (``<root>/.preforl-tmp-*``, ignored by Minari's listings) and renamed into
``<root>/<id>`` only when complete; on any failure the temporary folder is removed. An id that is
already on disk is the cache and is never rewritten. ``combine_datasets`` (``minari.combine_datasets``
of local datasets, e.g. MuJoCo medium + expert) writes the same way.

Dict observations (goal environments) are flattened by ``flatten_observations``: the
``observation`` entry, then ``desired_goal`` if present (``achieved_goal`` is dropped, it repeats
part of ``observation``); a dict without ``observation`` concatenates all keys in sorted order.
An ``image`` entry (uint8 frames, image-based MetaWorld) is not flattened: it is loaded as the
dataset's ``images`` and the other entries form the state vector. Frames are stored raw
(lossless), not with Minari's default JPEG encoding.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_storage import is_image_space
from minari.namespace import create_namespace, list_local_namespaces

from preforl.data.trajectories import DatasetError, Episode, TrajectoryDataset

__all__ = ["MinariEpisode", "SuccessRule", "combine_datasets", "dataset_digest", "dataset_exists",
           "dataset_path", "datasets_root", "flatten_observations", "load_trajectories",
           "missing_dataset_error", "success_from_infos", "success_from_infos_or_return",
           "success_from_return", "write_dataset"]

_TMP_PREFIX = ".preforl-tmp-"
_STALE_TMP_S = 24 * 3600  # temp folders older than this are leftovers of killed writers
_ENV_LOCK = threading.Lock()  # the temp root is selected through MINARI_DATASETS_PATH

SuccessRule = Callable[[Any], bool]
IMAGE_KEY = "image"  # Dict-observation entry holding uint8 frames (H, W, 3)


@dataclass(frozen=True)
class MinariEpisode:
    """One episode to write into a Minari dataset, in Minari's layout (see the module
    docstring); loading gives training's ``trajectories.Episode``, without the final
    observation."""

    observations: np.ndarray | dict[str, np.ndarray]  # T+1 rows
    actions: np.ndarray  # (T, act_dim)
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    infos: dict[str, np.ndarray] = field(default_factory=dict)  # each (T, ...)
    seed: int | None = None


def datasets_root() -> Path:
    """The folder Minari reads: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def dataset_path(dataset_id: str) -> Path:
    return datasets_root() / dataset_id


def dataset_exists(dataset_id: str) -> bool:
    return (dataset_path(dataset_id) / "data" / "metadata.json").is_file()


def _env_spec(env_id: str, env_kwargs: Mapping[str, Any]) -> gym.envs.registration.EnvSpec | None:
    """A JSON-serialisable spec for ``env_id`` with ``env_kwargs``, or None if it has none."""
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        return None
    spec = replace(spec, kwargs={**spec.kwargs, **dict(env_kwargs)})
    try:
        spec.to_json()
    except (TypeError, ValueError):  # e.g. a lambda entry point (Meta-World/MT1)
        return None
    return spec


def _build_and_publish(dataset_id: str, build: Callable[[Path], Any]) -> bool:
    """Writes dataset ``dataset_id`` atomically (see the module docstring): ``build(tmp_root)``
    makes it with Minari's datasets root switched to ``tmp_root``, a new hidden folder under the
    real root; the complete dataset is then renamed into the real root. False if a concurrent
    writer published it first. The temporary folder is removed in every case, and those that
    killed writers left are swept first."""
    root = datasets_root()
    root.mkdir(parents=True, exist_ok=True)
    _sweep_stale_temps(root)
    tmp_root = root / f"{_TMP_PREFIX}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp_root.mkdir()
    try:
        with _datasets_root_at(tmp_root):
            build(tmp_root)
        return _publish(tmp_root, dataset_id)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)


@contextlib.contextmanager
def _datasets_root_at(path: Path) -> Iterator[None]:
    with _ENV_LOCK:
        old = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = str(path)
        try:
            yield
        finally:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old


def _sweep_stale_temps(root: Path) -> None:
    now = time.time()
    for tmp in root.glob(_TMP_PREFIX + "*"):
        with contextlib.suppress(OSError):
            if now - tmp.stat().st_mtime > _STALE_TMP_S:
                shutil.rmtree(tmp, ignore_errors=True)


def _buffer(index: int, ep: MinariEpisode) -> EpisodeBuffer:
    n = len(ep.actions)
    for name in ("rewards", "terminations", "truncations"):
        if len(getattr(ep, name)) != n:
            raise ValueError(f"episode {index}: {name} has {len(getattr(ep, name))} rows, not {n}")
    obs = ep.observations
    first = next(iter(obs.values())) if isinstance(obs, Mapping) else obs
    if len(first) != n + 1:
        raise ValueError(f"episode {index}: {len(first)} observations for {n} actions (need T+1)")
    return EpisodeBuffer(
        id=index,
        seed=ep.seed,
        observations={k: np.asarray(v) for k, v in obs.items()} if isinstance(obs, Mapping)
        else np.asarray(obs),
        actions=np.asarray(ep.actions),
        rewards=np.asarray(ep.rewards, dtype=np.float64),
        terminations=np.asarray(ep.terminations, dtype=bool),
        truncations=np.asarray(ep.truncations, dtype=bool),
        infos={k: np.asarray(v) for k, v in ep.infos.items()} or None,
    )


def write_dataset(
    dataset_id: str,
    episodes: Sequence[MinariEpisode],
    *,
    env_id: str | None,
    env_kwargs: Mapping[str, Any] | None,
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    description: str,
    algorithm_name: str | None = None,
    author: str = "preforl",
    author_email: str = "n/a",
    code_permalink: str = "preforl (local)",
    requirements: list[str] | None = None,
    extra_metadata: Mapping[str, Any] | None = None,
) -> bool:
    """Writes ``episodes`` as Minari dataset ``dataset_id``, atomically; False if it exists.

    The env spec (``env_id`` with ``env_kwargs``) is stored when it serialises, so that
    ``recover_environment()`` works; ``env_id`` and ``env_kwargs`` are also put in the metadata
    (``preforl_env_id``, ``preforl_env_kwargs`` as JSON) in every case.
    """
    if dataset_exists(dataset_id):
        return False
    buffers = [_buffer(i, ep) for i, ep in enumerate(episodes)]
    kwargs = dict(env_kwargs or {})
    spec = _env_spec(env_id, kwargs) if env_id else None
    metadata = {"preforl_env_id": env_id or "", "preforl_env_kwargs": json.dumps(kwargs),
                **dict(extra_metadata or {})}

    def build(_: Path) -> None:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=UserWarning, module=r"minari\..*")
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=spec, eval_env=spec,
                observation_space=observation_space, action_space=action_space,
                algorithm_name=algorithm_name, author=author, author_email=author_email,
                code_permalink=code_permalink, description=description,
                requirements=requirements, data_format="hdf5", **_lossless(observation_space),
            )
            dataset.storage.update_metadata(metadata)

    return _build_and_publish(dataset_id, build)


def _lossless(space: gym.Space[Any]) -> dict[str, bool]:
    """Minari JPEG-encodes image spaces by default, which is lossy (frames come back off by a
    few levels on most pixels); frames are stored raw instead. Other datasets keep Minari's
    default, so their files (and digests) do not change."""
    spaces = space.spaces.values() if isinstance(space, gym.spaces.Dict) else [space]
    return {"jpeg_encoding": False} if any(is_image_space(s) for s in spaces) else {}


def _publish(tmp_root: Path, dataset_id: str) -> bool:
    """Renames the complete dataset built under ``tmp_root`` into the datasets root; False if
    a concurrent writer published it first."""
    namespace = minari.dataset.minari_dataset.parse_dataset_id(dataset_id)[0]
    if namespace is not None and namespace not in list_local_namespaces():
        with contextlib.suppress(ValueError):  # created meanwhile by another writer
            create_namespace(namespace)
    target = dataset_path(dataset_id)
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(tmp_root / dataset_id, target)
    except OSError:
        if not dataset_exists(dataset_id):  # not a concurrent writer winning the race
            raise
        return False
    return True


def combine_datasets(
    dataset_id: str,
    source_ids: Sequence[str],
    *,
    extra_metadata: Mapping[str, Any] | None = None,
    missing_hint: str | None = None,
) -> bool:
    """Writes the local datasets ``source_ids`` as one dataset ``dataset_id`` with
    ``minari.combine_datasets``, atomically like ``write_dataset``; False if it exists.
    A missing source raises ``DatasetError`` naming it (and ``missing_hint`` or its download)."""
    if dataset_exists(dataset_id):
        return False
    sources = []
    for source in source_ids:
        try:
            sources.append(minari.load_dataset(source, download=False))
        except FileNotFoundError:
            raise missing_dataset_error(source, missing_hint) from None

    def build(tmp_root: Path) -> None:
        (tmp_root / dataset_id).parent.mkdir(parents=True, exist_ok=True)
        combined = minari.combine_datasets(sources, dataset_id)
        combined.storage.update_metadata(dict(extra_metadata or {}))

    return _build_and_publish(dataset_id, build)


def flatten_observations(obs: np.ndarray | Mapping[str, Any]) -> np.ndarray:
    """A flat array from a Box or Dict observation (single or batched, see module docstring)."""
    if not isinstance(obs, Mapping):
        return np.asarray(obs)
    if "observation" in obs:
        keys = ["observation"] + (["desired_goal"] if "desired_goal" in obs else [])
    else:
        keys = sorted(obs)
    return np.concatenate([flatten_observations(obs[k]) for k in keys], axis=-1)


def success_from_infos(episode: Any, key: str = "success") -> bool:
    """Success = ``infos[key]`` true at any step (KeyError when the infos lack it)."""
    infos = episode.infos or {}  # None when the dataset stored no infos
    return bool(np.any(np.asarray(infos[key])))


def success_from_return(eta: float) -> SuccessRule:
    """Success = undiscounted return strictly above ``eta``."""

    def rule(episode: Any) -> bool:
        return float(np.sum(episode.rewards)) > eta

    return rule


def success_from_infos_or_return(eta: float) -> SuccessRule:
    """``success_from_infos`` where the episode's infos have ``success``, else
    ``success_from_return(eta)`` (published datasets that did not record it)."""
    by_return = success_from_return(eta)

    def rule(episode: Any) -> bool:
        if "success" in (episode.infos or {}):
            return success_from_infos(episode)
        return by_return(episode)

    return rule


def missing_dataset_error(dataset_id: str, missing_hint: str | None) -> DatasetError:
    """The error for a dataset that is not on disk: where it was looked for, how to make it."""
    fix = missing_hint or f"minari download {dataset_id}"
    return DatasetError(
        f"Minari dataset {dataset_id!r} is not on disk: searched {dataset_path(dataset_id)} "
        f"(datasets folder {datasets_root()}, set by MINARI_DATASETS_PATH). Create it with: {fix}"
    )


def load_trajectories(
    dataset_id: str,
    success_rule: SuccessRule = success_from_infos,
    *,
    missing_hint: str | None = None,
) -> TrajectoryDataset:
    """Reads a local Minari dataset into a ``TrajectoryDataset`` (final observations dropped)."""
    try:
        dataset = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        raise missing_dataset_error(dataset_id, missing_hint) from None
    space = dataset.action_space
    if not isinstance(space, gym.spaces.Box):
        raise DatasetError(f"dataset {dataset_id!r} has a {type(space).__name__} action space; "
                           f"only continuous Box actions are supported")
    episodes = []
    for ep in dataset.iterate_episodes():
        obs, images = ep.observations, None
        if isinstance(obs, Mapping) and IMAGE_KEY in obs:
            images = np.asarray(obs[IMAGE_KEY])[:-1]
            obs = {key: value for key, value in obs.items() if key != IMAGE_KEY}
        obs = flatten_observations(obs)
        actions = np.asarray(ep.actions).reshape(len(ep.rewards), -1)
        if len(obs) != len(actions) + 1:
            raise DatasetError(f"dataset {dataset_id!r} episode {ep.id} has {len(obs)} "
                               f"observations for {len(actions)} actions (expected T+1)")
        try:
            success = bool(success_rule(ep))
        except KeyError as err:
            raise DatasetError(
                f"dataset {dataset_id!r} episode {ep.id} has no infos[{err.args[0]!r}]; use a "
                f"return threshold instead (success_from_return(eta))") from None
        episodes.append(Episode(obs[:-1].reshape(len(actions), -1), actions,
                                np.asarray(ep.rewards), success, images))
    return TrajectoryDataset.from_episodes(
        episodes, np.asarray(space.low).ravel(), np.asarray(space.high).ravel(), dataset_id)


def dataset_digest(dataset_id: str, *, missing_hint: str | None = None) -> str:
    """First 16 hex digits of a sha256 over the dataset's files (relative names and bytes). A
    load-time variant ``<id>+<variant>`` (nothing of its own on disk: Maze2D's relabelled
    failures for CPL, ``preforl/data/maze2d.py``) hashes its base dataset's files, then the
    variant's name."""
    base, plus, variant = dataset_id.partition("+")
    data = dataset_path(base) / "data"
    if not data.is_dir():
        raise missing_dataset_error(base, missing_hint)
    digest = hashlib.sha256()
    for file in sorted(p for p in data.rglob("*") if p.is_file()):
        digest.update(file.relative_to(data).as_posix().encode() + b"\0")
        with open(file, "rb") as handle:
            for chunk in iter(lambda: handle.read(1 << 20), b""):
                digest.update(chunk)
    if plus:
        digest.update(b"\0variant\0" + variant.encode())
    return digest.hexdigest()[:16]
