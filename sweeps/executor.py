"""Evaluation episodes as Ray tasks: the Ray implementation of ``preforl.evaluate.Executor``.

Tasks launched inside a trial run in the trial's placement group. The trial reserves one
1-CPU bundle per evaluation worker next to its training bundle (``trial_resources``), so these
tasks always have room: a sweep cannot deadlock on its own evaluations, however few CPUs the
cluster has. The trial's own process plays one job meanwhile: training and evaluation never
overlap, so its training CPUs (and GPU) would otherwise wait.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import ray
import torch
from ray import tune

from preforl.evaluate import EpisodeRecord, EvalJob, run_episodes

__all__ = ["RayExecutor", "trial_resources"]


def trial_resources(cpus: int, gpus: float, eval_workers: int) -> tune.PlacementGroupFactory:
    """Bundle 0 trains (``cpus``, ``gpus``); one 1-CPU bundle per evaluation worker."""
    train = {"CPU": cpus, **({"GPU": gpus} if gpus else {})}
    return tune.PlacementGroupFactory([train] + [{"CPU": 1}] * eval_workers)


@ray.remote(num_cpus=1)
def _run_episodes_task(job: EvalJob) -> list[EpisodeRecord]:
    torch.set_num_threads(1)  # one bundle, one core
    return run_episodes(job)


class RayExecutor:
    """Runs the first evaluation job in this process, the policy on ``local_device``, while
    the others run as Ray tasks (on their CPU), and gathers the records in job order."""

    def __init__(self, local_device: str | torch.device = "cpu") -> None:
        self.local_device = str(local_device)

    def map(self, fn: Callable[[EvalJob], list[EpisodeRecord]],
            jobs: Sequence[EvalJob]) -> list[list[EpisodeRecord]]:
        if fn is not run_episodes:
            raise ValueError("RayExecutor runs preforl.evaluate.run_episodes jobs only")
        if not jobs:
            return []
        remote = [_run_episodes_task.remote(dataclasses.replace(job, device="cpu"))
                  for job in jobs[1:]]
        try:
            first = run_episodes(dataclasses.replace(jobs[0], device=self.local_device))
        except BaseException:
            for task in remote:
                ray.cancel(task)
            raise
        return [first, *ray.get(remote)]
