"""Reads a sweep's runs back from MLflow: one ``RunResult`` per finished trial run.

A trial run is a child run tagged ``suite``, ``task``, ``algo``, ``ablation`` (the schema of
``tracking.schema``); its score is the last logged ``eval/score`` (the highest step), its curve every
``eval/score`` point. Runs that are still running, failed, or never evaluated are counted, not
used, so a partial sweep gives partial tables.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace
from functools import cache

from mlflow import MlflowClient
from mlflow.entities import Run, ViewType
from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID

from preforl.catalog import get_spec
from preforl.config import TrainConfig
from preforl.errors import PreforlError
from tracking import schema
from tracking.mlflow_logger import TrackingError, param_text, search_all_runs

__all__ = ["LoadedRuns", "RunResult", "load_runs"]


@dataclass(frozen=True)
class RunResult:
    run_id: str
    suite: str
    task: str
    algo: str
    ablation: str
    seed: int
    params: dict[str, str]
    # the hyperparameters the sweep varied, with this run's values, and those fixed differently
    # by other sweeps of the same suite, profile and ablation (``--set policy=gaussian``)
    swept: dict[str, str]
    score: float  # eval/score at the last evaluated step
    curve: tuple[tuple[int, float], ...]  # (step, eval/score), steps increasing
    profile: str = ""  # the trial's profile tag (paper | quick); "" when the run has none
    sweep: str = ""  # the sweep's parent run id: runs paired by seed must share it
    success_rule: str = ""  # which rule made its dataset's D+ ("": the suite's documented one)

    def setting(self, without: str | None = None) -> str:
        """The swept values as ``name=value, ...`` (minus ``without``): runs of one algorithm
        with different settings are different columns, never pooled."""
        return ", ".join(f"{k}={v}" for k, v in self.swept.items() if k != without)


@dataclass
class LoadedRuns:
    results: list[RunResult]
    parent_run_ids: list[str]  # the sweeps' parent runs, where the report is logged
    skipped: Counter = field(default_factory=Counter)  # reason -> number of trial runs
    # FINISHED runs of search configurations a scheduler stopped early (tag stopped_at_step):
    # not in ``results``, so no table counts them as run to the end; the search section does
    stopped: list[Run] = field(default_factory=list)

    @property
    def skipped_text(self) -> str:
        """``"1 failed, 2 running"``; empty when no trial run was left out."""
        return ", ".join(f"{n} {why}" for why, n in sorted(self.skipped.items()))


def load_runs(client: MlflowClient, experiments: list[str]) -> LoadedRuns:
    """Every finished, evaluated trial run of the named experiments."""
    ids = []
    for name in experiments:
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            known = sorted(e.name for e in client.search_experiments(view_type=ViewType.ALL))
            raise TrackingError(
                f"no experiment {name!r} at {client.tracking_uri.partition('?')[0]}; experiments there: "
                f"{', '.join(known) or 'none'} (pass one with --experiment)")
        ids.append(experiment.experiment_id)
    loaded = LoadedRuns(results=[], parent_run_ids=[])
    for run in search_all_runs(client, ids):
        tags = run.data.tags
        if MLFLOW_PARENT_RUN_ID not in tags:
            if schema.SWEEP in tags:
                loaded.parent_run_ids.append(run.info.run_id)
            continue
        if not all(key in tags for key in schema.TRIAL_TAGS):
            loaded.skipped["not a trial run"] += 1
        elif run.info.status != "FINISHED":
            loaded.skipped[run.info.status.lower()] += 1
        elif schema.STOPPED_AT in tags:
            loaded.skipped["stopped early by the scheduler"] += 1
            loaded.stopped.append(run)
        else:
            curve = _score_curve(client, run.info.run_id)
            if not curve:
                loaded.skipped["no eval/score"] += 1
                continue
            loaded.results.append(RunResult(
                run_id=run.info.run_id, suite=tags["suite"], task=tags["task"],
                algo=tags["algo"], ablation=tags["ablation"], seed=int(tags.get(schema.SEED, -1)),
                params=_with_defaults(tags, dict(run.data.params)),
                swept=_swept(tags, run.data.params),
                score=curve[-1][1], curve=curve, profile=tags.get(schema.PROFILE, ""),
                sweep=tags[MLFLOW_PARENT_RUN_ID],
                success_rule=tags.get(schema.SUCCESS_RULE, "")))
    loaded.results = _with_fixed_settings(loaded.results)
    return loaded


# params that are not part of what a run measures (nor differ between runs of one setting)
NOT_SETTINGS = frozenset({"algo", schema.SEED, schema.DATASET_ID, "eval_every", "log_every",
                          "checkpoint_every", "encoder_chunk"})


def _with_fixed_settings(results: list[RunResult]) -> list[RunResult]:
    """A hyperparameter a sweep fixed rather than swept is part of what a run measures where
    it sets a run apart: runs of one algorithm (suite, profile, ablation) that differ in it
    (BC with ``--set policy=gaussian`` beside the main table's BC, image runs beside state
    runs), or a run whose value is not its profile's (BC as a Gaussian alone in a report).
    Every run of the group gets such hyperparameters into ``swept``, after the swept ones, so
    tables, comparisons and figures never pool different settings and say what each column
    is (and PREFORL is compared with the baseline of its own setting)."""
    groups: dict[tuple[str, str, str], list[RunResult]] = {}
    for run in results:
        groups.setdefault((run.suite, run.profile, run.ablation), []).append(run)
    settings = {key: _fixed_settings(runs) for key, runs in groups.items()}
    out = []
    for run in results:
        fixed = [n for n in settings[(run.suite, run.profile, run.ablation)] if n not in run.swept]
        out.append(replace(run, swept={**run.swept, **{n: run.params.get(n, "?") for n in fixed}})
                   if fixed else run)
    return out


def _fixed_settings(runs: list[RunResult]) -> list[str]:
    """The params, of one group's runs, that set runs apart without being swept: those taking
    more than one value among one algorithm's runs, and those a run holds off its profile."""
    names = sorted({n for r in runs for n in r.params} - NOT_SETTINGS - {"eval_episodes"})

    def differs_within_an_algo(name: str) -> bool:
        return any(len({r.params.get(name) for r in runs if r.algo == algo
                        and name not in r.swept}) > 1 for algo in {r.algo for r in runs})

    def off_profile(name: str) -> bool:
        return any(name not in r.swept and name in r.params and _off_profile(r, name)
                   for r in runs)

    return [n for n in names if differs_within_an_algo(n) or off_profile(n)]


def _with_defaults(tags: dict[str, str], params: dict[str, str]) -> dict[str, str]:
    """A run's params, with those it did not log at its profile's values: a run logged before
    a hyperparameter existed ran at what became its default (``eval_env``, ``success_return``,
    ``bc_steps`` joined later), so it is not another setting than a newer run's."""
    expected = _profile_params(tags["suite"], tags.get(schema.PROFILE, ""),
                               params.get("obs", "state"), tags["algo"])
    return {**(expected or {}), **params}


def _swept(tags: dict[str, str], params: dict[str, str]) -> dict[str, str]:
    return {name: params.get(name, "?") for name in schema.swept_names(tags)}


def _score_curve(client: MlflowClient, run_id: str) -> tuple[tuple[int, float], ...]:
    """One point per step; a step logged twice (a resumed trial) keeps its latest value."""
    latest: dict[int, tuple[int, float]] = {}
    for metric in client.get_metric_history(run_id, schema.SCORE):
        if metric.step not in latest or metric.timestamp >= latest[metric.step][0]:
            latest[metric.step] = (metric.timestamp, metric.value)
    return tuple((step, value) for step, (_, value) in sorted(latest.items()))


def _off_profile(run: RunResult, name: str) -> bool:
    """Whether the run's ``name`` is not the value its suite's profile gives it."""
    expected = _profile_params(run.suite, run.profile, run.params.get("obs", "state"), run.algo)
    return expected is not None and name in expected and run.params[name] != expected[name]


@cache
def _profile_params(suite: str, profile: str, obs: str, algo: str) -> dict[str, str] | None:
    """The params a run of ``profile`` logs without --set (None: no such suite or profile, or
    an algorithm from outside the package that this process cannot import)."""
    try:
        config = TrainConfig.from_values({**get_spec(suite).profile_values(profile, obs),
                                          "algo": algo})
    except PreforlError:
        return None
    return {name: param_text(value) for name, value in config.to_params().items()}

