"""The MLflow run schema (docs/architecture.md, "MLflow run schema"): the names a sweep writes
with (``sweeps/mlflow_callback.py``) and the report reads with (``tracking/results.py``).

One parent run per sweep, found again by ``SWEEP``; one child run per trial under it
(``mlflow.parentRunId``), found again by ``TRIAL_KEY`` and tagged with ``trial_tags`` and the
``RUN_INFO`` its reports carry. Params are the hyperparameter names of
``preforl.config.TrainConfig`` and of the algorithm's own (``Algorithm.Hyperparameters``) plus
``DATASET_ID``; metrics ``train/*`` and ``eval/*`` with their gradient step, ``SCORE`` the
suite's headline number.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

__all__ = ["ARTIFACT_CHECKPOINT", "ARTIFACT_CONFIG", "ARTIFACT_REPORT", "ASKED_BY", "CONFIG",
           "DATASET_ID", "ERROR", "GIT_COMMIT", "PROFILE", "ROUND", "RUN_INFO", "SCORE", "SEED", "STOPPED_AT",
           "STOPPED_BY", "SUCCESS_RULE", "SWEEP", "SWEPT", "TRIAL_KEY", "TRIAL_TAGS", "swept_names",
           "trial_tags"]

SWEEP = "sweep"  # parent run: the sweep's name
TRIAL_KEY = "trial_key"  # child run: the trial's name (suite, task, algo, swept values, seed)
TRIAL_TAGS = ("suite", "task", "algo", "ablation")  # every trial run has these
SEED = "seed"
PROFILE = "profile"
SWEPT = "swept"  # the hyperparameters the sweep varies, comma-separated
GIT_COMMIT = "git_commit"
ERROR = "error"  # a failed trial's last error
# A search's member runs (sweeps/search/plan.py): the configuration they belong to, and where the
# scheduler stopped it early (such runs are FINISHED but never counted as run to the end).
CONFIG = "config"  # the configuration's name, shared by its (task, seed) runs
STOPPED_BY = "stopped_by"  # the scheduler that stopped the configuration early (asha)
STOPPED_AT = "stopped_at_step"  # the gradient step it was stopped at
# where a trial ran (its reports), the precision it trained in (precision=auto resolved), and
# the algorithm it ran there: its import path and source digest (preforl.algorithms.provenance);
# and which rule made its dataset's D+ ("" where the suite's documented one does)
SUCCESS_RULE = "success_rule"
RUN_INFO = ("dataset_id", "node_id", "device", "gpu_ids", "trained_precision", "algo_path",
            "algo_digest", SUCCESS_RULE)
DATASET_ID = "dataset_id"  # param: the Minari dataset a trial trained on
SCORE = "eval/score"
# a trial of a round added by --until-decided (sweeps/rounds.py): its round, and the claims
# whose open verdicts asked for it
ROUND = "round"
ASKED_BY = "asked_by"
ARTIFACT_CONFIG = "config.json"  # the trial's resolved config
ARTIFACT_CHECKPOINT = "checkpoint"  # the trial's final checkpoint folder
ARTIFACT_REPORT = "report"  # the report, on the sweeps' parent runs
# MLflow's own names (the UI reads them; spelled out so that importing the schema loads no
# mlflow): a run's description, shown on its page (mlflow.utils.mlflow_tags.MLFLOW_RUN_NOTE),
# written on the sweeps' parent runs; and the experiment kind, which every sweep's experiment
# is tagged with: model training, not GenAI.
DESCRIPTION = "mlflow.note.content"
EXPERIMENT_KIND = "mlflow.experimentKind"
TRAINING_KIND = "custom_model_development"


def trial_tags(*, suite: str, task: str, algo: str, ablation: str, seed: int, profile: str,
               swept: Iterable[str], git_commit: str) -> dict[str, Any]:
    """A trial run's tags."""
    return {"suite": suite, "task": task, "algo": algo, "ablation": ablation, SEED: seed,
            PROFILE: profile, GIT_COMMIT: git_commit, SWEPT: ",".join(swept)}


def swept_names(tags: dict[str, str]) -> list[str]:
    """The swept hyperparameters a trial run's tags name."""
    return [name for name in tags.get(SWEPT, "").split(",") if name]
