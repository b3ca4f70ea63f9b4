"""Aggregate statistics for comparing PREFORL with baselines across tasks and seeds.

Follows the practice of Agarwal et al. (2021), "Deep Reinforcement Learning at the Edge of the
Statistical Precipice" (NeurIPS 2021), as implemented in their ``rliable`` library:

* **Interquartile mean (IQM)**: the mean of the middle 50% of all (run, task) scores pooled
  together, i.e. ``scipy.stats.trim_mean(x, 0.25)`` (``floor(n / 4)`` values are cut from each end).
* **Stratified bootstrap confidence interval**: runs (seeds) are resampled with replacement
  independently within each task, the statistic is recomputed on every resample, and the
  percentile interval of the bootstrap distribution is reported.
* **Probability of improvement** ``P(X > Y)``: per task, the Mann-Whitney U statistic divided by
  ``n_x * n_y`` (the fraction of run pairs where X beats Y, ties counting 1/2), averaged over tasks.
  Its interval resamples the runs of X and of Y independently within each task.

These describe (the report's tables, comparisons and figures); they do not decide. At 3 seeds a
task the percentile bootstrap of the IQM difference covers about 0.85-0.91 of simulated
campaigns (``python -m tracking.calibrate``), so the claims' verdicts use t intervals
(``tracking.inference.effects``) instead.

Scores are given either as a ``(runs x tasks)`` array or as a mapping ``task -> scores over seeds``
(tasks may then have different numbers of runs).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

__all__ = ["BOOTSTRAP_MIN_SEEDS", "Scores", "Seed", "Statistic", "TaskScores", "compare", "iqm",
           "probability_of_improvement", "probability_of_improvement_ci", "stratified_bootstrap",
           "stratified_bootstrap_ci"]

TaskScores = Mapping[str, Sequence[float] | np.ndarray]
Scores = TaskScores | np.ndarray
Statistic = Callable[[list[np.ndarray]], float]
Seed = int | np.random.Generator | None
BOOTSTRAP_MIN_SEEDS = 3  # fewer seeds per task: a bootstrap interval is only their range


def _per_task(scores: Scores | Sequence[np.ndarray], name: str = "scores") -> list[np.ndarray]:
    """Scores as a list of finite 1-D arrays, one per task; ValueError when anything is empty."""
    if isinstance(scores, Mapping):
        columns = [np.asarray(v, dtype=float).ravel() for v in scores.values()]
    elif isinstance(scores, np.ndarray):
        arr = np.asarray(scores, dtype=float)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2:
            raise ValueError(f"{name}: expected a (runs x tasks) array, got shape {arr.shape}")
        columns = [arr[:, t] for t in range(arr.shape[1])]
    else:  # a sequence of per-task arrays, as handed to a statistic
        columns = [np.asarray(v, dtype=float).ravel() for v in scores]
    if not columns:
        raise ValueError(f"{name}: no tasks")
    for t, col in enumerate(columns):
        if col.size == 0:
            raise ValueError(f"{name}: task #{t} has no runs")
        if not np.all(np.isfinite(col)):
            raise ValueError(f"{name}: task #{t} has non-finite scores")
    return columns


def iqm(scores: Scores | Sequence[np.ndarray]) -> float:
    """Interquartile mean of all scores pooled over runs and tasks."""
    # scipy.stats.trim_mean(x, 0.25) by hand: the same values, without its per-call argument
    # handling (some 0.4 ms), which a 2000-resample bootstrap pays on every resample
    pooled = np.sort(np.concatenate(_per_task(scores)))
    cut = pooled.size // 4
    return float(pooled[cut:pooled.size - cut].mean())


def _check(reps: int, confidence: float) -> None:
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def _resample(columns: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
    return [col[rng.integers(0, col.size, size=col.size)] for col in columns]


def _interval(boot: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(boot, [alpha, 100.0 - alpha])
    return float(low), float(high)


def stratified_bootstrap(
    scores: Scores | Sequence[np.ndarray],
    statistic: Callable[[list[np.ndarray]], float | np.ndarray],
    reps: int = 2000,
    seed: Seed = 0,
) -> np.ndarray:
    """The statistic on ``reps`` stratified resamples (runs drawn with replacement within each
    task), stacked: shape ``(reps,)``, or ``(reps, ...)`` for an array-valued statistic.

    ``statistic`` receives a list of per-task 1-D score arrays (one resample)."""
    _check(reps, 0.5)
    columns = _per_task(scores)
    rng = np.random.default_rng(seed)
    return np.array([statistic(_resample(columns, rng)) for _ in range(reps)])


def stratified_bootstrap_ci(
    scores: Scores | Sequence[np.ndarray],
    statistic: Statistic = iqm,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: Seed = 0,
) -> tuple[float, float, float]:
    """``(point, low, high)``: the statistic and its stratified-bootstrap percentile interval.

    ``statistic`` receives a list of per-task 1-D score arrays (one resample)."""
    _check(reps, confidence)
    columns = _per_task(scores)
    boot = stratified_bootstrap(columns, statistic, reps, seed)
    return (float(statistic(columns)), *_interval(boot, confidence))


def _poi(xs: list[np.ndarray], ys: list[np.ndarray]) -> float:
    per_task = []
    for x, y in zip(xs, ys, strict=True):
        diff = x[:, None] - y[None, :]
        per_task.append(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)
    return float(np.mean(per_task))


def _paired(x: TaskScores, y: TaskScores):
    tasks = [t for t in x if t in y]
    if not tasks:
        raise ValueError("no task is present in both score sets")
    return tasks, _per_task({t: x[t] for t in tasks}, "x"), _per_task({t: y[t] for t in tasks}, "y")


def probability_of_improvement(x: TaskScores, y: TaskScores) -> float:
    """Average over the tasks present in both of P(X > Y) (Mann-Whitney U / (n_x n_y))."""
    _, xs, ys = _paired(x, y)
    return _poi(xs, ys)


def probability_of_improvement_ci(
    x: TaskScores,
    y: TaskScores,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: Seed = 0,
) -> tuple[float, float, float]:
    """``(point, low, high)`` for P(X > Y); runs of X and Y are resampled within each task."""
    _check(reps, confidence)
    _, xs, ys = _paired(x, y)
    rng = np.random.default_rng(seed)
    boot = np.array([_poi(_resample(xs, rng), _resample(ys, rng)) for _ in range(reps)])
    return (_poi(xs, ys), *_interval(boot, confidence))


def compare(
    preforl: Mapping[str, Sequence[float]],
    baseline: Mapping[str, Sequence[float]],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """IQM with CI for each algorithm and P(PREFORL > baseline) with CI, on the common tasks.

    Returns ``{"tasks": [...], "preforl": {"iqm", "low", "high", "runs"},
    "baseline": {...}, "probability_of_improvement": {"point", "low", "high"}}``."""
    tasks, xs, ys = _paired(preforl, baseline)
    s_x, s_y, s_p = np.random.SeedSequence(seed).spawn(3)
    out: dict = {"tasks": tasks, "confidence": confidence}
    for name, cols, s in (("preforl", xs, s_x), ("baseline", ys, s_y)):
        point, low, high = stratified_bootstrap_ci(cols, iqm, reps, confidence, np.random.default_rng(s))
        out[name] = {"iqm": point, "low": low, "high": high, "runs": sum(c.size for c in cols)}
    x, y = dict(zip(tasks, xs, strict=True)), dict(zip(tasks, ys, strict=True))
    point, low, high = probability_of_improvement_ci(x, y, reps, confidence, np.random.default_rng(s_p))
    out["probability_of_improvement"] = {"point": point, "low": low, "high": high}
    return out
