"""The search trainable: one Tune trial = one configuration, trained on each of its tasks and
seeds in turn (``sweeps/search/plan.py``: ``GroupSpec.members``), judged on its score over them.

Every member run trains to the next evaluation point, is evaluated, and hands the turn on;
when all have, the trial reports the configuration's objective (``tracking.objective``: mean
or IQM of the normalised scores) with one checkpoint holding every member, so the searcher
and ASHA see the grouped score at each evaluation point, and a retried or resumed trial
continues every member from its last report. Each member keeps its own global RNG state
between turns, so a member trains exactly as it would alone (``train_trial``), bit for bit on
the CPU. Why in turn rather than vectorised: docs/benchmarks.md ("Seeds of a search trial").
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch

from preforl.data import minari_store
from preforl.data.trajectories import TrajectoryDataset
from preforl.evaluate import Executor, LocalExecutor
from preforl.policy import MLPPolicy
from preforl.run import evaluator, load_dataset
from preforl.seeding import rng_state, set_rng_state
from preforl.suites import get_suite
from preforl.trainer import Trainer
from sweeps.search.plan import GroupSpec
from sweeps.space import TrialSpec
from sweeps.trainable import algorithm_on_worker, checkpoint_folder
from tracking import schema
from tracking.objective import group_score

__all__ = ["OBJECTIVE", "GroupRun", "Member", "member_file", "train_group"]

OBJECTIVE = "objective"  # the reported metric the searcher and the scheduler see


def member_file(index: int) -> str:
    """A member's checkpoint inside the trial's checkpoint folder."""
    return f"member{index}.pt"


@dataclass
class Member:
    spec: TrialSpec
    trainer: Trainer
    dataset: TrajectoryDataset  # shared by the members of one task and base seed
    evaluate: Callable[[MLPPolicy], dict[str, float]] | None
    rng: dict[str, Any]  # the global RNG state it left off with


class GroupRun:
    """The member runs of one configuration, advanced together one evaluation interval at a
    time; knows nothing of Tune (``train_group`` reports it)."""

    def __init__(self, specs: list[TrialSpec], *, executor: Executor | None = None,
                 eval_jobs: int = 1, device: str | torch.device = "auto") -> None:
        from sweeps.trainable import HistoryLogger

        self.members: list[Member] = []
        self.datasets: dict[tuple[str, str, str, int], TrajectoryDataset] = {}
        saved = rng_state()
        for spec in specs:
            suite = get_suite(spec.suite)
            config = spec.config(suite)
            suite = suite.with_options(config)  # minari: the D+ rule and evaluation env it sets
            where = (spec.task, config.algo, config.obs, config.data_seed)
            if where not in self.datasets:  # one per task and base seed: shared by the seeds
                self.datasets[where] = load_dataset(suite, spec.task, algo=config.algo,
                                                    obs=config.obs, seed=config.data_seed)
            trainer = Trainer.create(config, self.datasets[where], logger=HistoryLogger(),
                                     device=device)
            evaluate = None
            if config.eval_episodes:
                evaluate = evaluator(suite, spec.task, trainer.config,
                                     executor or LocalExecutor(trainer.device), jobs=eval_jobs)
            self.members.append(Member(spec, trainer, self.datasets[where], evaluate, rng_state()))
        set_rng_state(saved)
        config = self.members[0].trainer.config
        self.steps = config.steps
        self.interval = max(1, config.eval_every or config.steps)

    @property
    def step(self) -> int:
        return min(m.trainer.step for m in self.members)

    @property
    def done(self) -> bool:
        return self.step >= self.steps

    def advance(self) -> dict[str, dict[str, float]]:
        """Trains every member to the next evaluation point and evaluates it there; returns
        each member's last metrics by its key (``train_seconds``, ``eval_seconds`` added)."""
        target = min(self.steps, (self.step // self.interval + 1) * self.interval)
        out = {}
        for member in self.members:
            set_rng_state(member.rng)
            started = time.perf_counter()
            metrics = member.trainer.fit(until=target)
            metrics["train_seconds"] = time.perf_counter() - started
            if member.evaluate:
                metrics.update(member.trainer.run_evaluation(member.evaluate))
                metrics["eval_seconds"] = (time.perf_counter() - started
                                           - metrics["train_seconds"])
            member.rng = rng_state()
            out[member.spec.key] = metrics
        return out

    def objective(self, metrics: dict[str, dict[str, float]], statistic: str) -> float:
        """The configuration's score over its members at this evaluation point."""
        scores: dict[str, list[float]] = {}
        for member in self.members:
            scores.setdefault(member.spec.task, []).append(
                float(metrics[member.spec.key][schema.SCORE]))
        return group_score(self.members[0].spec.suite, scores, statistic)

    def save(self, folder: Path) -> None:
        """One checkpoint per member (``member_file``), each with its own RNG state."""
        saved = rng_state()
        for index, member in enumerate(self.members):
            set_rng_state(member.rng)
            member.trainer.save(folder / member_file(index))
        set_rng_state(saved)

    def load(self, folder: Path) -> None:
        saved = rng_state()
        for index, member in enumerate(self.members):
            member.trainer.load(folder / member_file(index))
            member.rng = rng_state()  # Trainer.load set the checkpoint's global RNG state
        set_rng_state(saved)

    def drain_history(self, key: str) -> list[dict[str, Any]]:
        from sweeps.trainable import HistoryLogger

        member = next(m for m in self.members if m.spec.key == key)
        return cast(HistoryLogger, member.trainer.logger).drain()


def train_group(trial: dict[str, Any]) -> None:
    """The Tune function trainable of a search (``sweeps/search/tuner.py``)."""
    import ray
    from ray import tune

    from sweeps.executor import RayExecutor

    group = GroupSpec.from_dict(trial["group"])
    algorithm = algorithm_on_worker(group.algo)  # before the configs, which resolve it too
    specs = group.members(group.params(trial))
    eval_workers = int(trial["eval_workers"])
    torch.set_num_threads(max(1, int(trial["cpus"]) + eval_workers))
    executor = RayExecutor(local_device="cpu") if eval_workers else None
    run = GroupRun(specs, executor=executor, eval_jobs=1 + eval_workers)
    if executor is not None:
        executor.local_device = str(run.members[0].trainer.device)
    checkpoint = tune.get_checkpoint()
    if checkpoint:
        with checkpoint.as_directory() as folder:
            run.load(Path(folder))
    context = ray.get_runtime_context()
    info: dict[str, Any] = {
        **algorithm, "node_id": context.get_node_id(), "device": str(run.members[0].trainer.device),
        "trained_precision": run.members[0].trainer.config.precision,
        "gpu_ids": ",".join(str(g) for g in context.get_accelerator_ids().get("GPU", []))}
    datasets = {m.spec.key: m.dataset.dataset_id for m in run.members}
    digests = {} if checkpoint else {
        did: minari_store.dataset_digest(did) for did in set(datasets.values())}
    while not run.done:
        metrics = run.advance()
        members = {}
        for member in run.members:
            key = member.spec.key
            members[key] = {**metrics[key], "dataset_id": datasets[key],
                            "success_rule": member.dataset.success_rule,
                            "history": run.drain_history(key)}
            if digests:
                members[key]["dataset_digest"] = digests[datasets[key]]
        digests = {}
        with checkpoint_folder() as folder:
            run.save(folder)
            tune.report({OBJECTIVE: run.objective(metrics, group.statistic), "step": run.step,
                         "members": members, **info},
                        checkpoint=tune.Checkpoint.from_directory(folder))
