"""How often each interval method covers the truth, measured by simulating campaigns like a
real one (``python -m tracking.calibrate``; the report prints its rule's measured coverage).

The model, fitted to one compared pair of a real campaign (``fit``): per task, a seed's two
scores are bivariate normal with each side's observed mean and SD (ddof 1) and, where the pair
is paired by seed, the correlation its paired differences imply (0 otherwise); then clipped to
the score's bounds and rounded to its resolution (a success rate over E episodes moves in steps
of 100/E). The truth is the model's own expected difference per task, and its mean over tasks
(for the IQM method, the IQM difference of the model's pooled scores), from 200,000 draws a
task. A simulated campaign runs n seeds a setting; a simulated row that would get no verdict
(ceiling, floor, no spread) is left out, for every method, as the report leaves it out.

Methods. Per task: ``paired t`` (over the seeds' differences, n - 1 df; Welch's where every
difference is the same) and ``Welch t``. Over tasks: ``t over tasks`` (the mean of task-level
differences, T - 1 df), ``t over tasks' own errors`` (the same mean, the tasks' errors pooled
with Satterthwaite's df: tasks fixed), ``bootstrap over tasks`` (percentile, tasks resampled),
and ``IQM stratified bootstrap`` (the earlier rule: the IQM difference, seeds resampled within
each task, percentile). ``used`` marks the rule of ``tracking.inference.verdicts``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.stats import t as student_t

from tracking.inference.contrasts import Contrast
from tracking.inference.scales import scale_of
from tracking.inference.verdicts import BOUND_MARGIN

__all__ = ["AGGREGATE_METHODS", "Coverage", "PairModel", "TASK_METHODS", "coverage", "fit",
           "rule_coverage"]

PAIRED, WELCH = "paired t", "Welch t"
OVER_TASKS, OWN_ERRORS, TASK_BOOTSTRAP, IQM_BOOTSTRAP = (
    "t over tasks", "t over tasks' own errors", "bootstrap over tasks", "IQM stratified bootstrap")
TASK_METHODS = (PAIRED, WELCH)
AGGREGATE_METHODS = (OVER_TASKS, OWN_ERRORS, TASK_BOOTSTRAP, IQM_BOOTSTRAP)
TRUTH_DRAWS = 200_000
BOOTSTRAP_REPS = 500
Q = 0.975  # 95% intervals


@dataclass(frozen=True)
class PairModel:
    name: str  # claim id, comparison and setting
    tasks: tuple[str, ...]
    mean_a: np.ndarray  # (T,), on the pair's 0-100 scale
    sd_a: np.ndarray
    mean_b: np.ndarray
    sd_b: np.ndarray
    rho: np.ndarray  # correlation of a seed's two scores (0: unpaired)
    resolution: np.ndarray  # (T,) step of the score (0: continuous)
    bounds: tuple[float | None, float | None]
    paired: bool


@dataclass(frozen=True)
class Coverage:
    pair: str
    method: str
    seeds: int
    row: str  # task | aggregate
    coverage: float
    width: float  # mean width of the interval
    rows: int  # simulated rows with a verdict (the ones counted)
    used: bool


def fit(contrast: Contrast) -> PairModel:
    """The model of one compared pair (module docstring)."""
    scale = scale_of(contrast.setting.suite)
    tasks = tuple(contrast.a)
    a = [np.array(scale.normalize(t, contrast.scores(contrast.a)[t])) for t in tasks]
    b = [np.array(scale.normalize(t, contrast.scores(contrast.b)[t])) for t in tasks]
    sd_a = np.array([x.std(ddof=1) if x.size > 1 else 0.0 for x in a])
    sd_b = np.array([y.std(ddof=1) if y.size > 1 else 0.0 for y in b])
    paired = all(contrast.pairing(t).paired for t in tasks)
    rho = np.zeros(len(tasks))
    if paired:
        for i, t in enumerate(tasks):
            d = np.array(contrast.pairing(t).differences) * scale.factors.get(t, 1.0)
            if sd_a[i] > 0 and sd_b[i] > 0 and d.size > 1:
                implied = (sd_a[i] ** 2 + sd_b[i] ** 2 - d.var(ddof=1)) / (2 * sd_a[i] * sd_b[i])
                rho[i] = np.clip(implied, -1.0, 1.0)
    episodes = contrast.setting.episodes
    steps = 100.0 / float(episodes) if episodes.isdigit() and scale.bounds[1] == 100 else 0.0
    if contrast.setting.suite == "maze2d" and episodes.isdigit():  # mean of whole goals
        resolution = np.array([scale.factors.get(t, 1.0) / float(episodes) for t in tasks])
    else:
        resolution = np.full(len(tasks), steps)
    name = (f"{contrast.claim.id}: {contrast.label_a} vs {contrast.label_b} "
            f"({contrast.setting.text('')})")
    return PairModel(name, tasks, np.array([x.mean() for x in a]), sd_a,
                     np.array([y.mean() for y in b]), sd_b, rho, resolution, scale.bounds, paired)


def _draw(model: PairModel, shape: tuple[int, int], rng: np.random.Generator
          ) -> tuple[np.ndarray, np.ndarray]:
    """Scores of both sides, ``(campaigns, T, seeds)`` for ``shape = (campaigns, seeds)``."""
    campaigns, seeds = shape
    z1, z2 = rng.standard_normal((2, campaigns, len(model.tasks), seeds))
    rho = model.rho[:, None]
    a = model.mean_a[:, None] + model.sd_a[:, None] * z1
    b = model.mean_b[:, None] + model.sd_b[:, None] * (rho * z1 + np.sqrt(1 - rho**2) * z2)
    return _observed(model, a), _observed(model, b)


def _observed(model: PairModel, x: np.ndarray) -> np.ndarray:
    low, high = model.bounds
    x = np.clip(x, -np.inf if low is None else low, np.inf if high is None else high)
    step = model.resolution[:, None]
    return np.where(step > 0, np.round(x / np.where(step > 0, step, 1.0)) * step, x)


def _iqm(x: np.ndarray) -> np.ndarray:
    """IQM along the last axis."""
    x = np.sort(x, axis=-1)
    cut = x.shape[-1] // 4
    return x[..., cut:x.shape[-1] - cut].mean(axis=-1)


def _decidable(model: PairModel, a: np.ndarray, b: np.ndarray, pooled: bool) -> np.ndarray:
    """Where the verdict rule gives a verdict (``verdicts.no_verdict``): per task ``(R, T)``,
    or over the tasks pooled ``(R,)``."""
    axes = (1, 2) if pooled else (2,)
    both = np.concatenate([a, b], axis=-1)
    low, high = model.bounds
    blocked = np.zeros(both.shape[:1] if pooled else both.shape[:2], dtype=bool)
    if high is not None:
        blocked |= np.all(both >= high - BOUND_MARGIN, axis=axes)
    if low is not None:
        blocked |= np.all(both <= low + BOUND_MARGIN, axis=axes)
    flat = (np.ptp(a, axis=-1) == 0) & (np.ptp(b, axis=-1) == 0)  # (R, T)
    return ~(blocked | (flat.all(axis=-1) if pooled else flat))


def _welch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point, se, df) along the last axis."""
    n = a.shape[-1]
    va, vb = a.var(axis=-1, ddof=1), b.var(axis=-1, ddof=1)
    se2 = (va + vb) / n
    with np.errstate(invalid="ignore", divide="ignore"):
        df = np.where(se2 > 0, se2**2 / (((va / n) ** 2 + (vb / n) ** 2) / (n - 1)), n - 1.0)
    return a.mean(axis=-1) - b.mean(axis=-1), np.sqrt(se2), df


def _task_rule(model: PairModel, a: np.ndarray, b: np.ndarray, paired: bool
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point, se, df) per task: the paired t where ``paired`` (Welch's where the paired
    spread is 0), else Welch's."""
    point, se, df = _welch(a, b)
    if not paired:
        return point, se, df
    n = a.shape[-1]
    sd = (a - b).std(axis=-1, ddof=1)
    has_spread = sd > 0
    return point, np.where(has_spread, sd / np.sqrt(n), se), np.where(has_spread, n - 1.0, df)


def _half(se: np.ndarray, df: np.ndarray) -> np.ndarray:
    return student_t.ppf(Q, np.maximum(df, 1e-9)) * se


def coverage(model: PairModel, seeds: int, campaigns: int = 2000, seed: int = 0,
             methods: Iterable[str] = (*TASK_METHODS, *AGGREGATE_METHODS)) -> list[Coverage]:
    """Each method's coverage and mean width at ``seeds`` seeds a setting (module docstring)."""
    if seeds < 2:
        raise ValueError(f"seeds must be >= 2 for an interval, got {seeds}")
    rng = np.random.default_rng(seed)
    big_a, big_b = _draw(model, (1, TRUTH_DRAWS), rng)
    truth_task = big_a[0].mean(axis=-1) - big_b[0].mean(axis=-1)  # (T,)
    a, b = _draw(model, (campaigns, seeds), rng)
    methods = [m for m in methods if m in AGGREGATE_METHODS or m != PAIRED or model.paired]
    used_task = PAIRED if model.paired else WELCH
    out = []
    task_ok = _decidable(model, a, b, pooled=False)  # (R, T)
    for method in (m for m in methods if m in TASK_METHODS):
        point, se, df = _task_rule(model, a, b, method == PAIRED)
        half = _half(se, df)
        covered = np.abs(point - truth_task) <= half
        out.append(_summary(model, method, seeds, "task", covered, 2 * half, task_ok,
                            method == used_task))
    if len(model.tasks) < 2:
        return out
    agg_ok = _decidable(model, a, b, pooled=True)  # (R,)
    points, se, df = _task_rule(model, a, b, model.paired)  # (R, T)
    tasks = len(model.tasks)
    for method in (m for m in methods if m in AGGREGATE_METHODS):
        if method == IQM_BOOTSTRAP:
            truth = _iqm(big_a[0].reshape(-1)) - _iqm(big_b[0].reshape(-1))
            low, high = _iqm_bootstrap(a, b, rng)
            covered, width = (low <= truth) & (truth <= high), high - low
        else:
            truth = truth_task.mean()
            mean = points.mean(axis=-1)
            if method == TASK_BOOTSTRAP:
                idx = rng.integers(0, tasks, size=(campaigns, BOOTSTRAP_REPS, tasks))
                boot = np.take_along_axis(points[:, None, :], idx, axis=-1).mean(axis=-1)
                low, high = np.percentile(boot, [2.5, 97.5], axis=-1)
                covered, width = (low <= truth) & (truth <= high), high - low
            else:
                half = _aggregate_half(points, se, df, method == OWN_ERRORS)
                covered, width = np.abs(mean - truth) <= half, 2 * half
        out.append(_summary(model, method, seeds, "aggregate", covered, width, agg_ok,
                            method == OVER_TASKS))
    return out


def _aggregate_half(points: np.ndarray, se: np.ndarray, df: np.ndarray, own_errors: bool
                    ) -> np.ndarray:
    """Half-width over tasks: t over the task-level points (falling back to the tasks' own
    errors where they are all equal, as ``tasks_difference`` does), or the own errors."""
    tasks = points.shape[-1]
    v = se**2
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = np.sum(np.where(v > 0, v**2 / np.maximum(df, 1e-9), 0.0), axis=-1)
        own_df = np.where(spread > 0, v.sum(axis=-1) ** 2 / spread, 0.0)
    own = _half(np.sqrt(v.sum(axis=-1)) / tasks, own_df)
    if own_errors:
        return own
    sd = points.std(axis=-1, ddof=1)
    return np.where(sd > 0, _half(sd / np.sqrt(tasks), np.full(sd.shape, tasks - 1.0)), own)


def _iqm_bootstrap(a: np.ndarray, b: np.ndarray, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
    campaigns, tasks, seeds = a.shape
    rows = np.arange(tasks)[None, :, None]
    low, high = np.empty(campaigns), np.empty(campaigns)
    for r in range(campaigns):
        ia, ib = (rng.integers(0, seeds, size=(BOOTSTRAP_REPS, tasks, seeds)) for _ in "ab")
        boot = (_iqm(a[r][rows, ia].reshape(BOOTSTRAP_REPS, -1))
                - _iqm(b[r][rows, ib].reshape(BOOTSTRAP_REPS, -1)))
        low[r], high[r] = np.percentile(boot, [2.5, 97.5])
    return low, high


def _summary(model: PairModel, method: str, seeds: int, row: str, covered: np.ndarray,
             width: np.ndarray, counted: np.ndarray, used: bool) -> Coverage:
    n = int(counted.sum())
    return Coverage(model.name, method, seeds, row,
                    float(covered[counted].mean()) if n else float("nan"),
                    float(width[counted].mean()) if n else float("nan"), n, used)


def rule_coverage(contrasts: Iterable[Contrast], campaigns: int = 1000, seed: int = 0
                  ) -> dict[str, tuple[float, float, int]]:
    """The rule's coverage on these pairs at their own seeds: ``row -> (coverage over every
    counted row, the lowest pair's, rows counted)``, for ``task`` and ``aggregate``."""
    found: dict[str, list[Coverage]] = {"task": [], "aggregate": []}
    for contrast in contrasts:
        seeds = min(len(v) for side in (contrast.a, contrast.b) for v in side.values())
        if seeds < 2:
            continue
        model = fit(contrast)
        for c in coverage(model, seeds, campaigns, seed, (PAIRED, WELCH, OVER_TASKS)):
            if c.used and c.rows:
                found[c.row].append(c)
    out = {}
    for row, results in found.items():
        if results:
            total = sum(c.rows for c in results)
            out[row] = (sum(c.coverage * c.rows for c in results) / total,
                        min(c.coverage for c in results), total)
    return out
