"""One run end to end: suite + task + config -> dataset -> trainer -> evaluation -> result.

Shared by ``python -m preforl train`` and the sweep service's trainable. The run directory
holds ``checkpoint.pt`` (resumed automatically when present), ``metrics.jsonl`` and
``result.json``, which records the algorithm's ``algo_path`` and ``algo_digest``
(``preforl.algorithms.provenance``) beside the config.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from preforl.algorithms import get_algorithm, provenance
from preforl.config import TrainConfig
from preforl.data.trajectories import TrajectoryDataset
from preforl.errors import PreforlError
from preforl.evaluate import Executor, LocalExecutor, evaluate_policy
from preforl.logger import JsonlLogger, Logger
from preforl.policy import MLPPolicy
from preforl.suites import Suite
from preforl.trainer import CHECKPOINT_NAME, Trainer, read_checkpoint, resolve_device

__all__ = ["RESULT", "evaluate_saved_run", "evaluator", "load_dataset", "prepare_output_dir",
           "set_threads", "train_run"]

RESULT = "result.json"


def prepare_output_dir(out: str | Path) -> Path:
    """Creates ``out`` and checks it is writable before any work is done."""
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise PreforlError(
            f"cannot write to output directory {str(path)!r} ({error.strerror}); pass a writable "
            f"--out DIR"
        ) from None
    return path


def load_dataset(suite: Suite, task: str, *, collect_missing: bool = True,
                 algo: str | None = None, obs: str = "state", seed: int = 0) -> TrajectoryDataset:
    """The task's dataset, a generated suite's the one collected with base seed ``seed``
    (``TrainConfig.data_seed``), generated (and cached) if missing. An ``algo`` that contrasts
    failures gets the suite's ``failures_dataset`` where it has one (e.g. relabelled
    failures); ``obs="image"`` the suite's image dataset. ``suite``: as the run uses it, its
    dataset options bound (``Suite.with_options``)."""
    suite = suite.for_obs(obs)
    if suite.collect is not None and collect_missing:
        suite.collect(task, seed=seed)  # returns at once when the dataset is cached
    if algo is not None and get_algorithm(algo).needs_failures and suite.failures_dataset:
        return suite.failures_dataset(task, seed)
    return suite.load_dataset(task, seed)


def evaluator(suite: Suite, task: str, config: TrainConfig, executor: Executor | None = None,
              jobs: int = 1) -> Callable[[MLPPolicy], dict[str, float]]:
    """``policy -> eval metrics`` for the trainer: the suite's score on fixed episode seeds
    (``suite`` as the run uses it: ``Suite.with_options(config)``)."""
    suite = suite.for_obs(config.obs)
    seeds = suite.eval_seeds(task, config.seed, config.eval_episodes)
    make_env = suite.env_factory(task)

    def evaluate(policy: MLPPolicy) -> dict[str, float]:
        records = evaluate_policy(policy, make_env, seeds, executor=executor, jobs=jobs,
                                  num_envs=suite.eval_envs, stop_on_success=suite.stop_on_success,
                                  precision=config.precision)
        return suite.score(task, records)

    return evaluate


def train_run(
    suite: Suite,
    task: str,
    config: TrainConfig,
    out: str | Path,
    *,
    dataset: TrajectoryDataset | None = None,
    logger: Logger | None = None,
    executor: Executor | None = None,
    eval_jobs: int = 1,
    device: str | torch.device = "auto",
    progress: bool = False,
) -> dict[str, Any]:
    """Trains (resuming from ``out/checkpoint.pt`` if there is one), evaluates, writes and
    returns ``result.json``'s content."""
    suite.check_run(task, config)
    suite = suite.with_options(config)
    device = resolve_device(device)  # a missing GPU fails before any data is made
    out = prepare_output_dir(out)
    finished = out / RESULT
    if finished.exists():
        previous: dict[str, Any] = json.loads(finished.read_text())
        if previous["config"] == config.to_params() and previous["steps"] == config.steps:
            return previous  # this exact run already finished
    checkpoint = out / CHECKPOINT_NAME
    resume_step: int | None = None
    started = time.perf_counter()
    dataset = dataset or load_dataset(suite, task, algo=config.algo, obs=config.obs,
                                      seed=config.data_seed)
    trainer = Trainer.create(config, dataset, device=device)
    if checkpoint.exists():
        state = read_checkpoint(checkpoint)  # refuses pickled objects, with its own message
        try:
            trainer.load_state_dict(state)
        except ValueError as error:
            raise PreforlError(f"{checkpoint} does not match this run: {error}; use another "
                               f"--out or delete the directory to start over") from None
        resume_step = trainer.step
    trainer.logger = logger or JsonlLogger(out / "metrics.jsonl", resume_from=resume_step)
    algorithm = provenance(config.algo)  # which code this run trains with
    trainer.logger.log_params({**config.to_params(), **algorithm,
                               "dataset_id": dataset.dataset_id,
                               "success_rule": dataset.success_rule, "suite": suite.name,
                               "task": task})
    executor = executor or LocalExecutor(trainer.device)  # in-process: the trainer's device
    evaluate = (evaluator(suite, task, trainer.config, executor, eval_jobs)  # precision resolved
                if config.eval_episodes else None)
    summary = trainer.fit(evaluate=evaluate, checkpoint_path=checkpoint, progress=progress)
    result = {
        "suite": suite.name,
        "task": task,
        "dataset_id": dataset.dataset_id,
        "success_rule": dataset.success_rule,  # which rule made D+ ("": the suite's own)
        "config": config.to_params(),
        **algorithm,
        "steps": trainer.step,
        "resumed_from": resume_step,
        "seconds": time.perf_counter() - started,
        "train": {k.removeprefix("train/"): v for k, v in summary.items() if k.startswith("train/")},
        "eval": {k.removeprefix("eval/"): v for k, v in summary.items() if k.startswith("eval/")},
    }
    tmp = out / (RESULT + ".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, out / RESULT)
    trainer.logger.log_artifact(out / RESULT)
    return result


def evaluate_saved_run(run_dir: str | Path, *, episodes: int | None = None,
                       device: str | torch.device = "auto") -> dict[str, float]:
    """Re-evaluates the policy saved in a run directory of ``train_run``, the policy on
    ``device`` (auto: a GPU if there is one)."""
    from preforl.suites import get_suite

    device = resolve_device(device)
    run_dir = Path(run_dir)
    if not (run_dir / RESULT).exists() or not (run_dir / CHECKPOINT_NAME).exists():
        raise PreforlError(f"{run_dir} holds no finished run ({RESULT} and {CHECKPOINT_NAME}); pass "
                           f"the --out directory of a `train` run")
    result = json.loads((run_dir / RESULT).read_text())
    config = TrainConfig.from_values(result["config"])
    if episodes is not None:
        config = config.replace(eval_episodes=episodes)
    suite = get_suite(result["suite"]).with_options(config)
    state = read_checkpoint(run_dir / CHECKPOINT_NAME)
    policy = MLPPolicy(**state["policy_init"])
    policy.load_state_dict(state["policy"])
    return evaluator(suite, result["task"], config, LocalExecutor(device))(policy.eval())


def set_threads(threads: int | None) -> None:
    """Torch intra-op threads; a sweep sets them to the trial's CPUs."""
    if threads:
        torch.set_num_threads(threads)
