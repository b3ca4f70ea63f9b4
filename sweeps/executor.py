"""Evaluation episodes as Ray tasks: the Ray implementation of ``preforl.evaluate.Executor``.

Tasks launched inside a trial run in the trial's placement group. The trial reserves one
1-CPU bundle per evaluation worker next to its training bundle (``trial_resources``), so these
tasks always have room: a sweep cannot deadlock on its own evaluations, however few CPUs the
cluster has.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import ray
from ray import tune

from preforl.evaluate import EpisodeRecord, EvalJob, run_episodes


def trial_resources(cpus: int, gpus: float, eval_workers: int) -> tune.PlacementGroupFactory:
    """Bundle 0 trains (``cpus``, ``gpus``); one 1-CPU bundle per evaluation worker."""
    train = {"CPU": cpus, **({"GPU": gpus} if gpus else {})}
    return tune.PlacementGroupFactory([train] + [{"CPU": 1}] * eval_workers)


@ray.remote(num_cpus=1)
def _run_episodes_task(job: EvalJob) -> list[EpisodeRecord]:
    import torch

    torch.set_num_threads(1)  # one bundle, one core
    return run_episodes(job)


class RayExecutor:
    """Runs each evaluation job as a Ray task and gathers the records."""

    def map(self, fn: Callable[[EvalJob], list[EpisodeRecord]],
            jobs: Sequence[EvalJob]) -> list[list[EpisodeRecord]]:
        if fn is not run_episodes:
            raise ValueError("RayExecutor runs preforl.evaluate.run_episodes jobs only")
        return ray.get([_run_episodes_task.remote(job) for job in jobs])
