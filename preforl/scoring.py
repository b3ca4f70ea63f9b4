"""Evaluation episodes -> a suite's metrics: the headline ``score`` first, then the summary every
suite reports (``success_rate``, ``return_mean``, ``episodes``). NaN where there are no episodes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from preforl.evaluate import EpisodeRecord

__all__ = ["episode_summary", "goals_score", "success_score"]


def episode_summary(records: Sequence[EpisodeRecord], success: np.ndarray | None = None
                    ) -> dict[str, float]:
    """Success rate (the episodes' own success, or ``success`` per episode), mean return and
    episode count."""
    if not records:
        nan = float("nan")
        return {"success_rate": nan, "return_mean": nan, "episodes": 0.0}
    successes = [r.success for r in records] if success is None else success
    return {"success_rate": float(np.mean(successes)),
            "return_mean": float(np.mean([r.episode_return for r in records])),
            "episodes": float(len(records))}


def success_score(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Headline = success % (success at any step of the episode)."""
    summary = episode_summary(records)
    return {"score": 100.0 * summary["success_rate"], **summary}


def goals_score(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Headline = mean goals reached per episode: the return under ``maze2d.GoalCounting``,
    which pays 1 per goal contact (continuing task, goal resampled on contact)."""
    summary = episode_summary(records)
    goals = np.array([r.episode_return for r in records], dtype=np.float64)
    std = float(goals.std()) if records else float("nan")
    return {"score": summary["return_mean"], "goals_mean": summary["return_mean"],
            "goals_std": std, **summary}
