"""Degradation operators that turn preferred (D+) steps into less preferred ones (paper sec. 3).

- ``degrade_actions`` is the action-based degradation ↓a of eq. 4: Gaussian noise whose std is
  a fraction ``sigma`` of each action dimension's range, clipped back into the action bounds.
- ``StateDegrader`` is the state-based degradation ↓s of eq. 5: each query state takes the
  action of its nearest neighbour in a pool of states (D-, or the whole dataset when D- is empty)
  whose score is at least ``margin`` lower, s' <= s - margin * |s|. Neighbours come from a FAISS
  ``IndexIVFFlat`` (approximate; the paper's choice) or an exact ``IndexFlatL2``. A query with no
  qualifying neighbour is reported as not found; the caller falls back to ↓a for it.

The pool index is meant to be built once per dataset, and every preferred step degraded in one
``degrade`` call (training keeps the result as its neighbour table, indexed per batch).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, TypeVar

import faiss
import numpy as np
import torch

if TYPE_CHECKING:
    from numpy.typing import DTypeLike

from preforl.degrade_checks import margin_check, n_neighbors_check, nprobe_check, sigma_check

__all__ = ["MIN_IVF_POOL", "StateDegrader", "degrade_actions"]

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

INDEX_TYPES = ("ivfflat", "flat")
MIN_IVF_POOL = 10_000  # smaller pools use the exact flat index (fast enough, nothing to train)
TRAIN_POINTS_PER_CENTROID = 40  # FAISS warns under 39 training points per centroid
_MIN_NLIST, _MAX_NLIST = 64, 65_536
_QUERY_CHUNK = 65_536  # queries per FAISS search call, bounds the (chunk, k) result arrays


def degrade_actions(
    actions: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    sigma: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Action-based degradation (eq. 4): clip(a + eps, low, high), eps ~ N(0, (sigma*(high-low))^2 I).

    actions: (..., A) floating tensor; low, high: (A,) action bounds; sigma: noise std as a
    fraction of the action range (0.01 = 1%). Returns a new tensor of the same shape, dtype and
    device as ``actions``.
    """
    if not torch.is_tensor(actions) or not actions.is_floating_point():
        raise ValueError("degrade_actions: actions must be a floating-point torch tensor")
    sigma_check(sigma).require("degrade_actions")
    low = torch.as_tensor(low, dtype=actions.dtype, device=actions.device)
    high = torch.as_tensor(high, dtype=actions.dtype, device=actions.device)
    act_dim = actions.shape[-1] if actions.ndim else None
    if low.shape != (act_dim,) or high.shape != (act_dim,):
        raise ValueError(
            f"degrade_actions: low and high must have shape ({act_dim},) to match actions "
            f"{tuple(actions.shape)}, got {tuple(low.shape)} and {tuple(high.shape)}"
        )
    if bool((high < low).any()):
        raise ValueError("degrade_actions: high must be >= low in every action dimension")
    noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
    return torch.clamp(actions + noise * (sigma * (high - low)), min=low, max=high)


class StateDegrader:
    """State-based degradation (eq. 5) against a fixed pool of (state, action, score) steps.

    pool_states (N, obs_dim), pool_actions (N, act_dim), pool_scores (N,): numpy or torch.
    n_neighbors: neighbours searched per query; nprobe: IVF lists visited per query (clamped to
    nlist); margin: a neighbour qualifies when its score s' <= s - margin * |s|.
    index: "ivfflat" (approximate) or "flat" (exact). "ivfflat" uses nlist ~ 4 sqrt(N) lists
    trained on a seeded subsample of ``TRAIN_POINTS_PER_CENTROID * nlist`` pool points, and falls
    back to "flat" for pools under ``MIN_IVF_POOL`` states unless ``nlist`` is given.
    ``index_type``, ``nlist``, ``nprobe`` and ``train_size`` tell which index was built.
    """

    def __init__(
        self,
        pool_states: np.ndarray | torch.Tensor,
        pool_actions: np.ndarray | torch.Tensor,
        pool_scores: np.ndarray | torch.Tensor,
        *,
        n_neighbors: int = 10,
        nprobe: int = 10,
        margin: float = 0.1,
        index: str = "ivfflat",
        nlist: int | None = None,
        train_size: int | None = None,
        seed: int = 0,
        pool_groups: np.ndarray | torch.Tensor | None = None,
    ) -> None:
        states = _to_numpy(pool_states, "pool_states", np.float32)
        actions = _to_numpy(pool_actions, "pool_actions")
        scores = _to_numpy(pool_scores, "pool_scores", np.float64)
        if states.ndim != 2 or states.shape[0] == 0 or states.shape[1] == 0:
            raise ValueError(
                "StateDegrader: empty pool or bad shape: pool_states must be (N, obs_dim) "
                f"with N >= 1, got {states.shape}"
            )
        n = states.shape[0]
        if actions.ndim != 2 or actions.shape[0] != n:
            raise ValueError(
                f"StateDegrader: pool_actions must be (N, act_dim) with N = {n} rows like "
                f"pool_states, got {actions.shape}"
            )
        if scores.shape != (n,):
            raise ValueError(
                f"StateDegrader: pool_scores must have shape ({n},) like pool_states' rows, "
                f"got {scores.shape}"
            )
        for name, array in (("pool_states", states), ("pool_actions", actions), ("pool_scores", scores)):
            _check_finite(array, name)
        n_neighbors_check(n_neighbors).require("StateDegrader")
        nprobe_check(nprobe).require("StateDegrader")
        margin_check(margin).require("StateDegrader")
        if index not in INDEX_TYPES:
            raise ValueError(f"StateDegrader: index must be one of {INDEX_TYPES}, got {index!r}")
        if nlist is not None and not (isinstance(nlist, int) and 1 <= nlist <= n):
            raise ValueError(f"StateDegrader: nlist must be an int in [1, N={n}], got {nlist!r}")

        self.obs_dim = states.shape[1]
        self.act_dim = actions.shape[1]
        self.n_neighbors = n_neighbors
        self.margin = float(margin)
        self._actions = actions
        self._scores = scores
        self._groups = None if pool_groups is None else _to_numpy(pool_groups, "pool_groups")
        if self._groups is not None and self._groups.shape != (n,):
            raise ValueError(f"StateDegrader: pool_groups must have shape ({n},), got "
                             f"{self._groups.shape}")
        self.nlist = (nlist or _auto_nlist(n)) if index == "ivfflat" else None
        self.nprobe: int | None
        self.train_size: int | None
        self._index: faiss.IndexIVFFlat | faiss.IndexFlatL2
        if self.nlist:
            self.index_type = "ivfflat"
            self.nprobe = min(nprobe, self.nlist)
            self._index, self.train_size = _build_ivf(states, self.nlist, train_size, seed)
            self._index.nprobe = self.nprobe
        else:
            self.index_type, self.nlist, self.nprobe, self.train_size = "flat", None, None, None
            self._index = faiss.IndexFlatL2(self.obs_dim)
            self._index.add(states)

    def degrade(self, states: ArrayT, scores: ArrayT | np.ndarray,
                groups: np.ndarray | torch.Tensor | None = None) -> tuple[ArrayT, ArrayT]:
        """Substitute actions for query states (..., obs_dim) with scores (...).

        ``groups`` (...), with ``pool_groups``: neighbours of the query's own group (e.g. its
        own trajectory, when the pool holds D+ itself) never qualify, so a state cannot pick
        its own action. Returns (actions (..., act_dim), found (...)), numpy for numpy states, torch for torch
        states (actions in the states' dtype and device, found a bool tensor). Where found is
        False no neighbour qualified and the action row is zeros.
        """
        query, query_scores = self._check_queries(states, scores)
        lead = query.shape[:-1]
        query_groups = None if groups is None else _to_numpy(groups, "groups").reshape(-1)
        actions, found = self._lookup(query.reshape(-1, self.obs_dim), query_scores.reshape(-1),
                                      query_groups)
        actions = actions.reshape(*lead, self.act_dim)
        found = found.reshape(lead)
        if torch.is_tensor(states):
            dtype = states.dtype if states.is_floating_point() else torch.float32
            return (
                torch.from_numpy(actions).to(device=states.device, dtype=dtype),
                torch.from_numpy(found).to(device=states.device),
            )
        return actions, found

    def search(
        self, states: np.ndarray | torch.Tensor, k: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Raw k-NN (default n_neighbors) of states (..., obs_dim) in the pool, ignoring scores.

        Returns squared L2 distances (..., k) float32 and pool row indices (..., k) int64,
        nearest first, -1 where the index returned fewer than k neighbours.
        """
        k = self.n_neighbors if k is None else k
        query = _to_numpy(states, "states", np.float32)
        if query.ndim < 1 or query.shape[-1] != self.obs_dim:
            raise ValueError(f"search: states must be (..., {self.obs_dim}), got {query.shape}")
        _check_finite(query, "states")
        flat = query.reshape(-1, self.obs_dim)
        dist, idx = _search_chunked(self._index, flat, k)
        return dist.reshape(*query.shape[:-1], k), idx.reshape(*query.shape[:-1], k)

    def _check_queries(self, states: ArrayT, scores: ArrayT | np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        query = _to_numpy(states, "states", np.float32)
        query_scores = _to_numpy(scores, "scores", np.float64)
        if query.ndim < 1 or query.shape[-1] != self.obs_dim:
            raise ValueError(
                f"degrade: states must be (..., {self.obs_dim}) like the pool, got {query.shape}"
            )
        if query_scores.shape != query.shape[:-1]:
            raise ValueError(
                f"degrade: scores must have shape {query.shape[:-1]} (one per state), "
                f"got {query_scores.shape}"
            )
        _check_finite(query, "states")
        _check_finite(query_scores, "scores")
        return query, query_scores

    def _lookup(self, query: np.ndarray, scores: np.ndarray,
                groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        n = query.shape[0]
        actions = np.zeros((n, self.act_dim), dtype=self._actions.dtype)
        found = np.zeros(n, dtype=bool)
        for lo in range(0, n, _QUERY_CHUNK):
            hi = min(lo + _QUERY_CHUNK, n)
            _, idx = self._index.search(np.ascontiguousarray(query[lo:hi]), self.n_neighbors)
            if groups is not None and self._groups is not None:
                same = self._groups[np.where(idx >= 0, idx, 0)] == groups[lo:hi, None]
                idx = np.where(same, -1, idx)
            rows, ok = _first_qualifying(idx, self._scores, scores[lo:hi], self.margin)
            found[lo:hi] = ok
            actions[lo:hi][ok] = self._actions[rows[ok]]
        return actions, found


def _first_qualifying(
    idx: np.ndarray, pool_scores: np.ndarray, scores: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per query, the pool row of the nearest neighbour with s' <= s - margin*|s|.

    idx (n, k) neighbour rows, nearest first, -1 = missing (never qualifies). Returns
    (rows (n,), found (n,)); rows is arbitrary where found is False.
    """
    valid = idx >= 0
    safe = np.where(valid, idx, 0)
    threshold = scores - margin * np.abs(scores)
    ok = valid & (pool_scores[safe] <= threshold[:, None])
    first = ok.argmax(axis=1)  # first True column = nearest qualifying neighbour
    return safe[np.arange(idx.shape[0]), first], ok.any(axis=1)


def _auto_nlist(n: int) -> int | None:
    """IVF list count for a pool of n states, or None when the exact index should be used."""
    if n < MIN_IVF_POOL:
        return None
    nlist = int(np.clip(round(4 * math.sqrt(n)), _MIN_NLIST, _MAX_NLIST))
    return min(nlist, n // 39)  # at least 39 training points per centroid


def _build_ivf(
    states: np.ndarray, nlist: int, train_size: int | None, seed: int
) -> tuple[faiss.IndexIVFFlat, int]:
    n, dim = states.shape
    if train_size is None:
        train_size = TRAIN_POINTS_PER_CENTROID * nlist
    train_size = max(nlist, min(int(train_size), n))
    if train_size < n:
        rows = np.sort(np.random.default_rng(seed).choice(n, size=train_size, replace=False))
        sample = np.ascontiguousarray(states[rows])
    else:
        sample = states
    index = faiss.IndexIVFFlat(faiss.IndexFlatL2(dim), dim, nlist)
    index.cp.seed = seed  # k-means initialisation
    index.train(sample)
    index.add(states)
    return index, train_size


def _search_chunked(index: faiss.Index, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    dist = np.empty((query.shape[0], k), dtype=np.float32)
    idx = np.empty((query.shape[0], k), dtype=np.int64)
    for lo in range(0, query.shape[0], _QUERY_CHUNK):
        hi = min(lo + _QUERY_CHUNK, query.shape[0])
        dist[lo:hi], idx[lo:hi] = index.search(np.ascontiguousarray(query[lo:hi]), k)
    return dist, idx


def _to_numpy(x: np.ndarray | torch.Tensor, name: str, dtype: DTypeLike | None = None
              ) -> np.ndarray:
    """numpy or torch -> contiguous numpy (CPU); dtype None keeps floats, ints become float32."""
    if torch.is_tensor(x):
        x = x.detach().cpu()
        if x.dtype in (torch.bfloat16, torch.float16):
            x = x.float()
        x = x.numpy()
    try:
        x = np.asarray(x)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a numpy array or torch tensor: {err}") from err
    if x.dtype == bool or not np.issubdtype(x.dtype, np.number):
        raise ValueError(f"{name} must hold numbers, got dtype {x.dtype}")
    if dtype is None:
        dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32
    return np.ascontiguousarray(x, dtype=dtype)


def _check_finite(x: np.ndarray, name: str) -> None:
    if x.size and not np.isfinite(x).all():
        bad = np.argwhere(~np.isfinite(x))[0]
        raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
