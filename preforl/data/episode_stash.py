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

Concurrent generations of one dataset (two trials of a task starting together on a fresh
machine) share the work through the stash: a generator ``claim``s an episode before making it
(a ``.000012.claim`` file created exclusively, naming its host, process and generator), makes
only the episodes no live generator has claimed, and reads the others' from the stash as they
come. A claim whose process is gone (killed) is taken over; on another host, sharing the
stash's folder, a claim is trusted for ``STALE_CLAIM_S``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from preforl.data.minari_store import MinariEpisode, datasets_root, success_from_infos

__all__ = ["EpisodeStash"]

STASH_FOLDER = ".preforl-partial"
STALE_CLAIM_S = 3600  # a claim of another host's generator, older than this, is taken over
WAIT_S = 1.0  # how often a generation looks for the episodes a concurrent one is making


class EpisodeStash:
    def __init__(self, dataset_id: str, fingerprint: dict[str, Any]) -> None:
        self.folder = datasets_root() / STASH_FOLDER / dataset_id
        self.fingerprint = json.dumps(fingerprint, sort_keys=True)
        self._claimant = f"{socket.gethostname()} {os.getpid()} {uuid.uuid4().hex}"

    def prepare(self) -> None:
        """Makes the stash this generation's: one that another generation left (other settings
        or versions) is dropped, one of this generation's, stopped or in progress, is kept."""
        manifest = self.folder / "fingerprint.json"
        ours = (manifest.read_text() == self.fingerprint if manifest.is_file()
                else not any(self.folder.glob("*.npz")))
        if not ours:
            self.clear()
        self._write_manifest()

    def gather(self, seeds: list[int], make: Callable[[int], MinariEpisode], *, bar: Any,
               published: Callable[[], bool]) -> list[MinariEpisode] | None:
        """The episodes of ``seeds``, in order: those stashed (by a stopped generation, or by a
        concurrent one as they come) are read, the others claimed, made by ``make(seed)`` and
        stashed; None once ``published()`` says a concurrent generation wrote the dataset.
        Before each episode it makes, it reads what the others stashed meanwhile, so ``bar``
        (a tqdm) counts them all."""
        records: dict[int, MinariEpisode] = {}
        successes = 0

        def keep(index: int, record: MinariEpisode) -> None:
            nonlocal successes
            records[index] = record
            successes += success_from_infos(record)
            bar.update(1)
            bar.set_postfix(success=successes)

        claimed: int | None = None
        try:
            while len(records) < len(seeds):
                if published():
                    return None
                missing = [i for i in range(len(seeds)) if i not in records]
                for index in missing:
                    if (record := self.get(index)) is not None:
                        keep(index, record)
                claimed = next((i for i in missing if i not in records and self.claim(i)), None)
                if claimed is None:  # what is left is being made by another generation
                    time.sleep(WAIT_S)
                    continue
                record = make(seeds[claimed])
                self.add(claimed, record)
                keep(claimed, record)
                claimed = None
        finally:
            if claimed is not None:  # stopped while making it: let a later generation make it
                self.release(claimed)
        return [records[i] for i in range(len(seeds))]

    def get(self, index: int) -> MinariEpisode | None:
        """Episode ``index`` if it is stashed (by this generator or a concurrent one)."""
        try:
            return _read(self._path(index))
        except FileNotFoundError:
            return None

    def claim(self, index: int) -> bool:
        """Whether this generator may make episode ``index`` now: True once it holds the claim,
        False if the episode is stashed or a live generator holds its claim."""
        path = self._claim_path(index)
        for _ in range(2):
            if self._path(index).is_file():
                return False
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
                with open(path, "x") as f:
                    f.write(self._claimant)
                return True
            except FileExistsError:
                if not _stale(path):
                    return False
                stale = path.with_name(f"{path.name}.{uuid.uuid4().hex}.stale")
                with contextlib.suppress(FileNotFoundError):  # another may take it over first
                    os.replace(path, stale)
                    stale.unlink()
        return False

    def release(self, index: int) -> None:
        """Gives up this generator's claim on episode ``index`` (stashed, or not to be made)."""
        path = self._claim_path(index)
        with contextlib.suppress(OSError):
            if path.read_text() == self._claimant:
                path.unlink()

    def add(self, index: int, record: MinariEpisode) -> None:
        """Stashes episode ``index``. A stash removed meanwhile (a concurrent generation of the
        same dataset finished and cleared it) is made again."""
        for _ in range(2):
            try:
                self._write_manifest()
                # ignore: mypy matches **arrays against savez's allow_pickle: bool too
                _write_atomic(self._path(index),
                              lambda f: np.savez(f, **_arrays(record)))  # type: ignore[arg-type]
                self.release(index)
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

    def _write_manifest(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        manifest = self.folder / "fingerprint.json"
        if not manifest.is_file():
            _write_atomic(manifest, lambda f: f.write(self.fingerprint.encode()))

    def _path(self, index: int) -> Path:
        return self.folder / f"{index:06d}.npz"

    def _claim_path(self, index: int) -> Path:
        return self.folder / f".{index:06d}.claim"


def _stale(claim: Path) -> bool:
    """Whether ``claim``'s generator is gone: its process has ended (this host), or the claim
    is older than ``STALE_CLAIM_S`` (another host). A claim that cannot be read yet (being
    written, or just removed) is live."""
    try:
        host, pid, _ = claim.read_text().split(" ")
        age = time.time() - claim.stat().st_mtime
    except (OSError, ValueError):
        return False
    if host != socket.gethostname():
        return age > STALE_CLAIM_S
    try:
        os.kill(int(pid), 0)  # signal 0: is the process there?
    except ProcessLookupError:
        return True
    except PermissionError:  # there, another user's
        pass
    return False


def _write_atomic(path: Path, write: Any) -> None:
    """Writes ``path`` whole or not at all. The temporary name is this writer's alone (not only
    its process's: two generations in one process's threads may write the manifest together)."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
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

