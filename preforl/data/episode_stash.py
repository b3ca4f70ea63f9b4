"""The finished episodes of a dataset generation, kept until its dataset is written, so that a
stopped generation (Ctrl-C, a killed job) resumes where it stopped.

Episodes go one file each (``000000.npz``, ...) under ``<datasets root>/.preforl-partial/<id>``
(hidden, so Minari's listings skip it; the dataset's own folder only ever appears complete, see
``minari_store``). Each file is written under a temporary name and renamed, so a file that is
there is whole. A stash is used only by a generation with the same ``fingerprint`` (the
generator's settings and the versions of the packages that make the episodes): a stash left by
other versions is dropped, not mixed in. Generators here are deterministic per episode seed, so
a resumed generation writes the same dataset as one that was never stopped
(tests/test_metaworld_data.py).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from preforl.data.minari_store import MinariEpisode, datasets_root

__all__ = ["EpisodeStash"]

STASH_FOLDER = ".preforl-partial"


class EpisodeStash:
    def __init__(self, dataset_id: str, fingerprint: dict[str, Any]) -> None:
        self.folder = datasets_root() / STASH_FOLDER / dataset_id
        self.fingerprint = json.dumps(fingerprint, sort_keys=True)

    def load(self) -> list[MinariEpisode]:
        """The episodes stashed so far, in order (none if the stash is another generation's)."""
        manifest = self.folder / "fingerprint.json"
        if not manifest.is_file() or manifest.read_text() != self.fingerprint:
            self.clear()
            return []
        records: list[MinariEpisode] = []
        while (path := self._path(len(records))).is_file():
            records.append(_read(path))
        return records

    def add(self, index: int, record: MinariEpisode) -> None:
        """Stashes episode ``index``. A stash removed meanwhile (a concurrent generation of the
        same dataset finished and cleared it) is made again."""
        for _ in range(2):
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
                manifest = self.folder / "fingerprint.json"
                if not manifest.is_file():
                    _write_atomic(manifest, lambda f: f.write(self.fingerprint.encode()))
                # ignore: mypy matches **arrays against savez's allow_pickle: bool too
                _write_atomic(self._path(index),
                              lambda f: np.savez(f, **_arrays(record)))  # type: ignore[arg-type]
                return
            except FileNotFoundError:
                continue
        raise FileNotFoundError(f"cannot keep episode {index} in {self.folder}")

    def clear(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
        for parent in self.folder.parents:  # empty namespace folders, up to the stash folder
            if parent == datasets_root():
                break
            try:
                parent.rmdir()
            except OSError:  # not empty (another dataset's stash), or already gone
                break

    def _path(self, index: int) -> Path:
        return self.folder / f"{index:06d}.npz"


def _write_atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def _arrays(record: MinariEpisode) -> dict[str, np.ndarray]:
    observations = record.observations
    arrays = ({f"obs/{k}": v for k, v in observations.items()} if isinstance(observations, dict)
              else {"obs": observations})
    arrays.update({f"info/{k}": v for k, v in record.infos.items()})
    arrays.update(actions=record.actions, rewards=record.rewards,
                  terminations=record.terminations, truncations=record.truncations,
                  seed=np.asarray([] if record.seed is None else [record.seed], dtype=np.int64))
    return arrays


def _read(path: Path) -> MinariEpisode:
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    observations: Any = arrays.pop("obs", None)
    if observations is None:
        observations = {k.removeprefix("obs/"): arrays.pop(k) for k in list(arrays)
                        if k.startswith("obs/")}
    infos = {k.removeprefix("info/"): arrays.pop(k) for k in list(arrays) if k.startswith("info/")}
    seed = arrays.pop("seed")
    return MinariEpisode(observations, arrays["actions"], arrays["rewards"],
                         arrays["terminations"], arrays["truncations"], infos,
                         int(seed[0]) if len(seed) else None)

