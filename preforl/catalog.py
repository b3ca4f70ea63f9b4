"""The benchmark suites as plain data: names, tasks, headline score and the paper's
hyperparameters per profile.

Nothing here imports a simulator, a dataset library or torch, so the report builder
(``tracking/``) and the command lines read it for free; ``preforl.suites`` adds each suite's
runtime (datasets, environments, scoring), importing that suite's simulators only when the
suite is used.

Profiles: ``paper`` is the paper's table for the suite (Table 11 for MetaWorld); ``quick`` is a
CPU-sized variant for laptops and CI, named as such because it differs from the paper (smaller
network, fewer steps and evaluation episodes). MetaWorld also has the paper's image setting
(Table 4): ``--set obs=image`` selects its image profiles (paper: Table 11 with the ResNet-50
encoder; quick: the small conv encoder).

The ``minari`` suite has no task list: its tasks are the ids of Minari datasets on this machine
(``dataset_tasks``), any of them, so its task check asks whether the dataset is on disk.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from preforl.errors import SuiteError

__all__ = ["ADROIT_ENVS", "ADROIT_KINDS", "ADROIT_TASKS", "ANTMAZE_TASKS", "MAZE2D_TASKS",
           "METAWORLD_TASKS", "MUJOCO_ENVS", "MUJOCO_KINDS", "MUJOCO_TASKS", "PROFILES", "SUITES",
           "SuiteSpec", "get_spec"]

PROFILES = ("paper", "quick")

METAWORLD_TASKS: tuple[str, ...] = (  # Table 4 (door-open stands for the duplicated Soccer)
    "hammer", "peg-insert-side", "peg-unplug-side", "soccer", "window-open", "sweep",
    "disassemble", "box-close", "lever-pull", "drawer-open", "push-wall", "button-press",
    "stick-push", "stick-pull", "pick-place-wall", "door-open",
)
MAZE2D_TASKS: tuple[str, ...] = ("umaze", "medium", "large")  # Table 3
ADROIT_ENVS = ("pen", "door", "hammer", "relocate")
ADROIT_KINDS = ("human", "cloned", "expert")
ADROIT_TASKS: tuple[str, ...] = tuple(f"{env}-{kind}" for env in ADROIT_ENVS
                                      for kind in ADROIT_KINDS)  # Table 1
MUJOCO_ENVS = ("halfcheetah", "walker2d", "hopper")
MUJOCO_KINDS = ("medium", "medium-expert")
MUJOCO_TASKS: tuple[str, ...] = tuple(f"{env}-{kind}" for kind in MUJOCO_KINDS
                                      for env in MUJOCO_ENVS)  # Table 2
ANTMAZE_TASKS: tuple[str, ...] = ("umaze-diverse", "large-play", "large-diverse")  # Table 9


@dataclass(frozen=True, kw_only=True)
class SuiteSpec:
    name: str
    tasks: tuple[str, ...]
    headline: str  # what eval/score means for this suite (the report says it)
    score_label: str  # eval/score as a figure's axis names it
    profiles: Mapping[str, Mapping[str, Any]]  # profile name -> hyperparameters
    # the profiles of the suite's image setting (obs=image), if it has one
    image_profiles: Mapping[str, Mapping[str, Any]] | None = None
    stop_on_success: bool = False  # episodes may end at first success without changing score
    # Environments an evaluation job steps in lockstep, one batched policy call per step for
    # all: more make each episode's share of the policy cheaper, but take longer to build for
    # a process's first evaluation (benchmarks/evaluate.py; docs/benchmarks.md has the
    # measured choice).
    eval_envs: int = 10
    # The range eval/score cannot leave, (low, high), None for an open end: a success rate's
    # (0, 100), goals per episode's floor 0; a claim's verdict needs runs away from a bound
    # (tracking.inference.verdicts)
    score_bounds: tuple[float | None, float | None] = (None, None)
    # tasks are the ids of local Minari datasets, any of them (``tasks`` is empty): a task is
    # valid where its dataset is on disk
    dataset_tasks: bool = False

    def profile_values(self, profile: str, obs: str = "state") -> Mapping[str, Any]:
        """The hyperparameters ``profile`` gives a run with ``obs`` observations (the image
        variant's profile for ``obs=image``)."""
        self.check_obs(obs)
        profiles = self.image_profiles if obs == "image" and self.image_profiles else self.profiles
        if profile not in profiles:
            raise SuiteError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
        return profiles[profile]

    def check_obs(self, obs: str) -> None:
        """Refuses ``obs=image`` for a suite with state observations only."""
        if obs == "image" and self.image_profiles is None:
            with_images = ", ".join(name for name, spec in SUITES.items() if spec.image_profiles)
            raise SuiteError(f"suite {self.name} has state observations only; obs=image is "
                             f"available for: {with_images}")

    def check_task(self, task: str) -> None:
        """Refuses a task outside the suite's list; for ``dataset_tasks``, a dataset id that is
        not on disk (Minari's storage is imported only then, so the report never loads it)."""
        if self.dataset_tasks:
            from preforl.data.minari_store import dataset_exists, missing_dataset_error

            if not dataset_exists(task):
                raise missing_dataset_error(task, None)
        elif task not in self.tasks:
            raise SuiteError(
                f"unknown task {task!r} for suite {self.name}; valid tasks: {', '.join(self.tasks)}"
            )

    def listed_tasks(self) -> tuple[str, ...]:
        """The suite's tasks, for a sweep's default or a campaign's ``all``; a suite of any
        local dataset has no list, so it asks for the ids."""
        if self.dataset_tasks:
            raise SuiteError(f"suite {self.name} trains on any local Minari dataset, so it has no "
                             f"task list: name the dataset ids (--tasks ID[,ID...]; `minari list "
                             f"local` shows those on disk)")
        return self.tasks

    def in_task_order(self, tasks: Iterable[str]) -> list[str]:
        """``tasks`` (once each) in the suite's order, those outside its list (dataset ids of a
        ``dataset_tasks`` suite) after them, sorted."""
        given = set(tasks)
        return [t for t in self.tasks if t in given] + sorted(given - set(self.tasks))


_METAWORLD_PAPER = {  # Table 11 on state observations (the paper's images: _METAWORLD_IMAGE_PAPER)
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 100, "window": 200, "batch_size": 64,
    "steps": 15000, "lr": 3e-4, "operators": "action", "sigma": 0.01,
    "hidden": (1024, 1024, 1024), "eval_episodes": 50, "eval_every": 5000,
}
_METAWORLD_QUICK = {  # CPU-sized: the paper's loss settings on a smaller net and budget
    **_METAWORLD_PAPER,
    "hidden": (256, 256, 256), "steps": 3000, "eval_episodes": 20, "eval_every": 1000,
    "precision": "auto",
}
# Table 11 as in the paper: 84x84 RGB, pre-trained ResNet-50 fine-tuned (appendix H.2), the
# MLP (1024, 1024, 1024) on its 2048 features; eval_every as for states (not in the table).
_METAWORLD_IMAGE_PAPER = {**_METAWORLD_PAPER, "obs": "image", "encoder": "resnet50"}
# CPU-sized, not the paper: the small conv encoder, a smaller batch and budget, and 10
# evaluation episodes (rendering is slow on a CPU: up to 500 frames an episode).
_METAWORLD_IMAGE_QUICK = {
    **_METAWORLD_QUICK, "obs": "image", "encoder": "conv", "batch_size": 16, "steps": 2000,
    "eval_episodes": 10, "eval_every": 1000,
}
_MAZE2D_PAPER = {  # Table 12
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 100, "window": 200, "batch_size": 64,
    "steps": 500, "lr": 3e-4, "operators": "action", "sigma": 0.01,
    "hidden": (1024, 1024, 1024), "eval_episodes": 50, "eval_every": 0,
}
_MAZE2D_QUICK = {  # CPU-sized: Table 12's loss settings and budget on a smaller net
    **_MAZE2D_PAPER,
    "hidden": (256, 256, 256), "eval_episodes": 20,
}

# eval_every (not in the tables): 5000, as for MetaWorld, i.e. 3 points per 15000-step run.
_ADROIT_PAPER = {  # Table 10 (eval: 20 episodes per point, Table 1)
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 64, "window": 200, "batch_size": 20,
    "steps": 15000, "lr": 3e-4, "operators": "action+state", "sigma": 0.01, "nprobe": 10,
    "n_neighbors": 10, "margin": 0.1, "hidden": (1024, 1024, 1024), "eval_episodes": 20,
    "eval_every": 5000,
}
_ADROIT_QUICK = {  # CPU-sized: Table 10's loss settings on a smaller net and budget
    **_ADROIT_PAPER,
    "hidden": (256, 256, 256), "steps": 3000, "eval_every": 1000, "precision": "auto",
}
_SPARSE_MUJOCO_PAPER = {  # Table 14 (eval: 50 episodes per point, Table 2)
    "gamma": 1.0, "alpha": 0.1, "lam": 0.5, "k": 100, "window": 200, "batch_size": 64,
    "steps": 15000, "lr": 3e-4, "operators": "action", "sigma": 0.01,
    "hidden": (1024, 1024, 1024), "eval_episodes": 50, "eval_every": 5000,
}
_SPARSE_MUJOCO_QUICK = {  # CPU-sized: Table 14's loss settings on a smaller net and budget
    **_SPARSE_MUJOCO_PAPER,
    "hidden": (256, 256, 256), "steps": 3000, "eval_episodes": 20, "eval_every": 1000,
    "precision": "auto",
}
# AntMaze: the paper gives no table. Our choice: the settings Tables 11 and 14 share (k 100,
# batch 64, 15000 steps; Maze2D's 500 steps, Table 12, look too few for an 8-joint ant); the
# action operator only, as for the other diverse, multi-start navigation data (Maze2D; the
# paper keeps the state operator for Adroit's narrow data, appendix H.1); 100 evaluation
# episodes, common for AntMaze in offline RL (a success %'s std error is then <= 5 points).
_ANTMAZE_PAPER = {**_SPARSE_MUJOCO_PAPER, "eval_episodes": 100}
_ANTMAZE_QUICK = {**_SPARSE_MUJOCO_QUICK}
# Any local Minari dataset: the paper has no setting for it. Our choice: Table 14's generic
# settings (the action operator, k 100 in a window of 200 steps, batch 64), as for AntMaze; the
# network's input and output sizes are the dataset's spaces (the policy is built from the data).
_MINARI_PAPER = {**_SPARSE_MUJOCO_PAPER}
_MINARI_QUICK = {**_SPARSE_MUJOCO_QUICK}

SUITES: dict[str, SuiteSpec] = {spec.name: spec for spec in (
    SuiteSpec(
        name="metaworld", tasks=METAWORLD_TASKS, headline="success % (success at any step)",
        score_label="success rate (%)",
        profiles={"paper": _METAWORLD_PAPER, "quick": _METAWORLD_QUICK},
        image_profiles={"paper": _METAWORLD_IMAGE_PAPER, "quick": _METAWORLD_IMAGE_QUICK},
        stop_on_success=True, score_bounds=(0.0, 100.0),
    ),
    # A reading of the gap to the paper, not one of its benchmarks: the same tasks and profiles,
    # with demonstrations that run the scripted policy for the whole episode (500 steps)
    # instead of stopping 25 steps after the first success.
    SuiteSpec(
        name="metaworld-full-demos", tasks=METAWORLD_TASKS,
        headline="success % (success at any step)", score_label="success rate (%)",
        profiles={"paper": _METAWORLD_PAPER, "quick": _METAWORLD_QUICK},
        stop_on_success=True, score_bounds=(0.0, 100.0),
    ),
    SuiteSpec(
        name="maze2d", tasks=MAZE2D_TASKS,
        headline="mean goals reached per episode (continuing, goal resampled on contact, "
                 "fixed start)",
        score_label="goals per episode",
        profiles={"paper": _MAZE2D_PAPER, "quick": _MAZE2D_QUICK}, eval_envs=25,
        score_bounds=(0.0, None),
    ),
    SuiteSpec(
        name="adroit", tasks=ADROIT_TASKS,
        headline="D4RL normalized score, 100*(mean return - ref_min)/(ref_max - ref_min)",
        score_label="normalized score",
        profiles={"paper": _ADROIT_PAPER, "quick": _ADROIT_QUICK},
    ),
    SuiteSpec(
        name="sparse-mujoco", tasks=MUJOCO_TASKS,
        headline="success % (episode return above the dataset's 75th-percentile return)",
        score_label="success rate (%)",
        profiles={"paper": _SPARSE_MUJOCO_PAPER, "quick": _SPARSE_MUJOCO_QUICK}, eval_envs=50,
        score_bounds=(0.0, 100.0),
    ),
    SuiteSpec(
        name="antmaze", tasks=ANTMAZE_TASKS, headline="success % (goal reached at any step)",
        score_label="success rate (%)",
        profiles={"paper": _ANTMAZE_PAPER, "quick": _ANTMAZE_QUICK}, stop_on_success=True,
        eval_envs=50, score_bounds=(0.0, 100.0),
    ),
    SuiteSpec(
        name="minari", tasks=(), dataset_tasks=True,
        headline="success % under the dataset's D+ rule (success infos at any step, else a "
                 "return threshold; the rule of each dataset is named below)",
        score_label="success rate (%)",
        profiles={"paper": _MINARI_PAPER, "quick": _MINARI_QUICK}, score_bounds=(0.0, 100.0),
    ),
)}


def get_spec(name: str) -> SuiteSpec:
    if name not in SUITES:
        raise SuiteError(f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}")
    return SUITES[name]
