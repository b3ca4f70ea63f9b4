"""The suites at run time: each suite's catalog entry (``preforl.catalog``) with its datasets,
evaluation environments and scoring.

``get_suite(name)`` imports that suite's data module (and so its simulators) the first time it
is asked for, so a MetaWorld run never loads gymnasium-robotics, and the report none of them.
A suite with an image setting (MetaWorld, ``--set obs=image``) has an ``image`` variant: a
suite of the same name whose dataset, evaluation env and profiles are the image ones.

The minari suite trains on any local Minari dataset (``preforl.data.minari_any``): what its
datasets are judged and evaluated by depends on two of the run's options (``success_return``,
``eval_env``), so a run uses the suite ``with_options(config)`` gives, those options bound.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from preforl.catalog import PROFILES, SUITES, SuiteSpec, get_spec
from preforl.config import TrainConfig
from preforl.data import seeds
from preforl.data.trajectories import TrajectoryDataset
from preforl.errors import ConfigError
from preforl.evaluate import EpisodeRecord
from preforl.scoring import goals_score, success_score

__all__ = ["LOADED", "PROFILES", "SUITES", "Suite", "get_suite"]


@dataclass(frozen=True, kw_only=True)
class Suite(SuiteSpec):
    # (task, base seed) -> the dataset; a suite of published datasets has one per task, so its
    # base seed is 0 (``check_dataset_seed``)
    load_dataset: Callable[[str, int], TrajectoryDataset]
    env_factory: Callable[[str], Callable[[], gym.Env]]  # task -> picklable env constructor
    score: Callable[[str, Sequence[EpisodeRecord]], dict[str, float]]  # (task, episodes)
    collect: Callable[..., str] | None = None  # generates the dataset (generated suites only)
    # (task, base seed) -> the id of the dataset ``collect(task, seed=...)`` makes, without
    # making it (generated suites only)
    dataset_id: Callable[[str, int], str] | None = None
    # the dataset of an algorithm that contrasts failures (CPL), where load_dataset's has too
    # few (maze2d: relabelled failures, D-), by (task, base seed)
    failures_dataset: Callable[[str, int], TrajectoryDataset] | None = None
    image: Suite | None = None  # the same suite on rendered images (obs=image), if it has one
    # the published Minari datasets a task reads (suites without ``collect``)
    published_ids: Callable[[str], Sequence[str]] | None = None
    # the task's evaluation env built without its dataset (from the env id's registered spec),
    # for wall-time calibration; None: ``env_factory`` needs no dataset
    probe_env: Callable[[str], Callable[[], gym.Env]] | None = None
    # this suite with a run's dataset options bound (minari: success_return, eval_env); None:
    # the suite takes none
    bind: Callable[[TrainConfig], Suite] | None = None
    # task -> refuses, before a run starts, data the run could not train or be evaluated on
    # (minari: spaces, evaluation env, an empty D+ or D-); None: loading says it, early enough
    check_data: Callable[[str], None] | None = None

    def for_obs(self, obs: str) -> Suite:
        """This suite for ``obs`` (``state`` | ``image``)."""
        if obs != "image":
            return self
        self.check_obs(obs)
        assert self.image is not None  # a suite with image profiles has its image variant
        return self.image

    def eval_seeds(self, task: str, seed: int, n: int) -> list[int]:
        """Reset seeds of ``n`` evaluation episodes of run seed ``seed`` (the same ranges for
        every suite and task, disjoint from every dataset's)."""
        return seeds.eval_seeds(n, seed)

    def missing_datasets(self, task: str) -> list[str]:
        """The published datasets ``task`` reads that are not on disk (generated ones are made
        when a run needs them)."""
        if self.published_ids is None:
            return []
        from preforl.data import minari_store

        return [did for did in self.published_ids(task) if not minari_store.dataset_exists(did)]

    def config(self, profile: str, **values: Any) -> TrainConfig:
        """The profile's hyperparameters with ``values`` (typed or strings) on top; with
        ``obs=image`` the image variant's profile."""
        obs = str(values.get("obs", "state")).strip()
        config = TrainConfig.from_values({**self.profile_values(profile, obs), **values})
        self.check_dataset_seed(config)
        self.check_dataset_options(config)
        return config

    def with_options(self, config: TrainConfig) -> Suite:
        """This suite as a run with ``config`` uses it: its dataset options bound (``bind``);
        the suite itself where it takes none."""
        return self.bind(config) if self.bind else self

    def check_run(self, task: str, config: TrainConfig) -> None:
        """Refuses, before anything starts, a run of ``task`` with ``config`` that could not
        go through: the task, the config's dataset seed and options, and the task's data
        (``check_data``) under them."""
        self.check_task(task)
        self.check_dataset_seed(config)
        self.check_dataset_options(config)
        bound = self.with_options(config)
        if bound.check_data is not None:
            bound.check_data(task)

    def check_dataset_options(self, config: TrainConfig) -> None:
        """Refuses ``success_return`` and ``eval_env`` on a suite that takes no dataset options:
        those suites have their own D+ rule and evaluation env."""
        given = [f"{name}={value}" for name, value in (("success_return", config.success_return),
                                                        ("eval_env", config.eval_env))
                 if value not in (None, "")]
        if given and self.bind is None:
            raise ConfigError(f"{' and '.join(given)}: for suite minari (any local Minari "
                              f"dataset); suite {self.name} has its own D+ rule and evaluation "
                              f"environment: drop it")

    def check_dataset_seed(self, config: TrainConfig) -> None:
        """Refuses a ``dataset_seed`` other than 0 where the datasets are published: there is
        one per task, so no other base seed to collect with."""
        if config.dataset_seed != 0 and self.collect is None:
            raise ConfigError(
                f"dataset_seed={config.dataset_seed} is for generated suites only (metaworld, "
                f"metaworld-full-demos, maze2d); suite {self.name} reads published datasets, "
                f"one per task: drop dataset_seed")
        if config.data_seed >= DATA_SEEDS:  # a demonstration's seeds stay below evaluation's
            raise ConfigError(
                f"dataset_seed={config.dataset_seed} asks for base seed {config.data_seed}; "
                f"generated datasets take base seeds 0-{DATA_SEEDS - 1} (their reset seeds stay "
                f"below the evaluation seeds'): pick a smaller one, or seeds below "
                f"{DATA_SEEDS} with dataset_seed=seed")


DATA_SEEDS = seeds.EVAL_SEED_BASE // seeds.SEED_BLOCK  # base seeds a generated dataset can take
LOADED: dict[str, Suite] = {}  # the suites built so far in this process, by name


def get_suite(name: str) -> Suite:
    """The suite ``name`` with its runtime (its data module imported the first time)."""
    if name not in LOADED:
        spec = get_spec(name)
        LOADED[name] = _RUNTIMES[spec.name](spec)
    return LOADED[name]


def _spec_fields(spec: SuiteSpec) -> dict[str, Any]:
    return {field.name: getattr(spec, field.name) for field in dataclasses.fields(SuiteSpec)}


def _metaworld(spec: SuiteSpec) -> Suite:
    from preforl.data import metaworld

    state = Suite(
        **_spec_fields(spec),
        load_dataset=lambda task, seed: metaworld.load(task, seed=seed),
        env_factory=lambda task: functools.partial(metaworld.make_env, task),
        score=lambda task, records: success_score(records),
        collect=metaworld.collect,
        dataset_id=lambda task, seed: metaworld.dataset_id(task, seed=seed),
    )
    assert spec.image_profiles is not None
    return dataclasses.replace(state, image=dataclasses.replace(
        state,
        profiles=spec.image_profiles,
        load_dataset=lambda task, seed: metaworld.load(task, seed=seed, obs="image"),
        env_factory=lambda task: functools.partial(metaworld.make_env, task, obs="image"),
        collect=functools.partial(metaworld.collect, obs="image"),
        dataset_id=lambda task, seed: metaworld.dataset_id(task, seed=seed, obs="image"),
    ))


def _metaworld_full_demos(spec: SuiteSpec) -> Suite:
    from preforl.data import metaworld

    full = metaworld.MAX_EPISODE_STEPS  # hold for the rest of the episode after success
    return Suite(
        **_spec_fields(spec),
        load_dataset=lambda task, seed: metaworld.load(task, seed=seed, hold_steps=full),
        env_factory=lambda task: functools.partial(metaworld.make_env, task),
        score=lambda task, records: success_score(records),
        collect=functools.partial(metaworld.collect, hold_steps=full),
        dataset_id=lambda task, seed: metaworld.dataset_id(task, seed=seed, hold_steps=full),
    )


def _maze2d(spec: SuiteSpec) -> Suite:
    from preforl.data import maze2d

    return Suite(
        **_spec_fields(spec),
        load_dataset=lambda task, seed: maze2d.load(task, seed=seed),
        env_factory=lambda task: functools.partial(maze2d.make_eval_env, task),
        score=lambda task, records: goals_score(records),
        collect=maze2d.collect,
        dataset_id=lambda task, seed: maze2d.dataset_id(task, seed=seed),
        # the relabelled trajectories are part of the data: drawn with the same base seed
        failures_dataset=lambda task, seed: maze2d.load_relabelled(task, seed=seed,
                                                                   relabel_seed=seed),
    )


def _adroit(spec: SuiteSpec) -> Suite:
    from preforl.data import adroit

    return Suite(
        **_spec_fields(spec),
        load_dataset=lambda task, seed: adroit.load(task),
        env_factory=lambda task: adroit.env_factory(task),
        score=adroit.score,
        published_ids=lambda task: [adroit.dataset_id(task)],
        probe_env=lambda task: _registered_env(adroit.ENV_IDS[adroit.split(task)[0]]),
    )


def _sparse_mujoco(spec: SuiteSpec) -> Suite:
    from preforl.data import mujoco

    return Suite(
        **_spec_fields(spec),
        load_dataset=lambda task, seed: mujoco.load(task),
        env_factory=lambda task: mujoco.env_factory(task),
        score=mujoco.score,
        published_ids=mujoco.published_ids,
        probe_env=lambda task: _registered_env(mujoco.ENV_IDS[mujoco.split(task)[0]]),
    )


def _antmaze(spec: SuiteSpec) -> Suite:
    from preforl.data import antmaze

    return Suite(
        **_spec_fields(spec),
        load_dataset=lambda task, seed: antmaze.load(task),
        env_factory=lambda task: antmaze.env_factory(task),
        score=lambda task, records: success_score(records),
        published_ids=lambda task: [antmaze.dataset_id(task)],
        probe_env=lambda task: _registered_env(antmaze.ENV_IDS[task]),
    )


def _minari(spec: SuiteSpec, success_return: float | None = None, eval_env: str = "") -> Suite:
    """The minari suite with these dataset options (unset: each dataset's own rule and env)."""
    from preforl.data import minari_any

    return Suite(
        **_spec_fields(spec),
        load_dataset=lambda task, seed: minari_any.load(task, success_return),
        env_factory=lambda task: minari_any.env_factory(task, success_return, eval_env),
        score=lambda task, records: minari_any.score(task, records, success_return),
        published_ids=lambda task: [task],
        bind=lambda config: _minari(spec, config.success_return, config.eval_env),
        check_data=lambda task: minari_any.check(task, success_return, eval_env),
    )


def _registered_env(env_id: str) -> Callable[[], gym.Env]:
    from preforl.data import d4rl

    return functools.partial(d4rl.make_env, gym.spec(env_id).to_json())


_RUNTIMES: dict[str, Callable[[SuiteSpec], Suite]] = {
    "metaworld": _metaworld, "metaworld-full-demos": _metaworld_full_demos, "maze2d": _maze2d,
    "adroit": _adroit, "sparse-mujoco": _sparse_mujoco, "antmaze": _antmaze, "minari": _minari,
}
