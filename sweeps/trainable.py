"""The Ray Tune function trainable: one trial = one PREFORL/BC/CPL run.

It trains in chunks of ``eval_every`` steps; after each chunk it evaluates (episodes fanned
out as Ray tasks when the trial has evaluation bundles) and reports the metrics with a
checkpoint, so a retried or resumed trial continues from its last report, not from zero. The
train metrics logged in between travel with the report as ``history`` (the driver's MLflow
callback logs each point with its own step). A trial that ends adds its own training and
evaluation seconds to this machine's calibration cache (``sweeps/estimate.py``), from which
``--dry-run`` estimates trials of its kind. The worker resolves the trial's algorithm again
(``algorithm_on_worker``), so its reports say which code it ran there.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import filelock
import ray
import torch
from ray import tune

from preforl.algorithms import provenance
from preforl.data import minari_store
from preforl.errors import ConfigError
from preforl.evaluate import LocalExecutor
from preforl.logger import NullLogger
from preforl.run import evaluator, load_dataset
from preforl.suites import get_suite
from preforl.trainer import CHECKPOINT_NAME, Trainer
from sweeps.estimate import record_trial
from sweeps.executor import RayExecutor
from sweeps.space import TrialSpec

__all__ = ["HistoryLogger", "algorithm_on_worker", "checkpoint_folder", "train_trial"]


class HistoryLogger(NullLogger):
    """Buffers train/eval metrics until the next report."""

    def __init__(self) -> None:
        self.points: list[dict[str, Any]] = []

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        self.points.append({"step": step, **metrics})

    def drain(self) -> list[dict[str, Any]]:
        points, self.points = self.points, []
        return points


@contextlib.contextmanager
def checkpoint_folder() -> Iterator[Path]:
    """An empty folder for a report's checkpoint until Ray has copied it into its storage.
    There is one per trial in the node's temp folder, emptied first: a killed attempt cannot
    remove its own, so what it left goes with the trial's next attempt on that node instead of
    staying in the temp folder for good."""
    trial_id = tune.get_context().get_trial_id()
    folder = Path(tempfile.gettempdir()) / f"preforl-checkpoint-{trial_id}"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def algorithm_on_worker(algo: str) -> dict[str, str]:
    """The trial's algorithm resolved on this worker, as its provenance tags (``algo_path``,
    ``algo_digest``: what this node ran). The driver resolved it before Ray started; a package
    importable there but not on this node fails here, with the message saying so."""
    try:
        return provenance(algo)
    except ConfigError as error:
        node = ray.get_runtime_context().get_node_id()
        raise ConfigError(f"{error} (on the Ray worker of node {node}: on a cluster, the "
                          f"algorithm's package must be installed on every node, or its folder "
                          f"be on every node's PYTHONPATH)") from None


def train_trial(trial: dict[str, Any]) -> None:
    spec = TrialSpec(**trial["spec"])
    algorithm = algorithm_on_worker(spec.algo)  # before the config, which resolves it too
    eval_workers = int(trial["eval_workers"])
    # Training and evaluation never overlap, so training may use every CPU of the trial.
    torch.set_num_threads(max(1, int(trial["cpus"]) + eval_workers))
    suite = get_suite(spec.suite)
    config = spec.config(suite)
    suite = suite.with_options(config)  # minari: the D+ rule and evaluation env it sets
    dataset = load_dataset(suite, spec.task, algo=config.algo, obs=config.obs,  # on the training node
                           seed=config.data_seed)
    trainer = Trainer.create(config, dataset, logger=HistoryLogger())
    checkpoint = tune.get_checkpoint()
    if checkpoint:
        with checkpoint.as_directory() as folder:
            trainer.load(Path(folder) / CHECKPOINT_NAME)
    evaluate = None
    if config.eval_episodes:  # one job in this process (on the trial's device), one per worker
        executor = (RayExecutor(local_device=trainer.device) if eval_workers
                    else LocalExecutor(trainer.device))
        evaluate = evaluator(suite, spec.task, trainer.config, executor, jobs=1 + eval_workers)
    context = ray.get_runtime_context()
    info = {**algorithm, "dataset_id": dataset.dataset_id, "success_rule": dataset.success_rule,
            "node_id": context.get_node_id(),
            "device": str(trainer.device), "trained_precision": trainer.config.precision,
            "gpu_ids": ",".join(str(g) for g in context.get_accelerator_ids().get("GPU", []))}
    if not checkpoint:
        info["dataset_digest"] = minari_store.dataset_digest(dataset.dataset_id)
    interval = max(1, config.eval_every or config.steps)
    done = checkpoint is not None and trainer.step >= config.steps
    first_step, spent = trainer.step, {"train_seconds": 0.0, "eval_seconds": 0.0, "episodes": 0}
    while not done:
        started = time.perf_counter()
        target = min(config.steps, (trainer.step // interval + 1) * interval)
        metrics = trainer.fit(until=target)
        timing = {"train_seconds": time.perf_counter() - started}
        if evaluate:
            metrics.update(trainer.run_evaluation(evaluate))
            timing["eval_seconds"] = time.perf_counter() - started - timing["train_seconds"]
            spent["episodes"] += config.eval_episodes
        for name, seconds in timing.items():
            spent[name] += seconds
        with checkpoint_folder() as folder:
            trainer.save(folder / CHECKPOINT_NAME)
            tune.report({**metrics, **info, **timing, "step": trainer.step,
                         "history": cast(HistoryLogger, trainer.logger).drain()},
                        checkpoint=tune.Checkpoint.from_directory(folder))
        done = trainer.step >= config.steps
    with contextlib.suppress(OSError, filelock.Timeout):  # a figure for --dry-run, never a failure
        record_trial(suite.for_obs(config.obs), spec.task, config,
                     int(trial["cpus"]) + eval_workers, train_seconds=spent["train_seconds"],
                     steps=trainer.step - first_step, eval_seconds=spent["eval_seconds"],
                     episodes=int(spent["episodes"]), eval_jobs=1 + eval_workers)
