"""Campaigns: a named, ordered list of sweeps kept as a TOML file (``sweeps/campaigns/NAME.toml``
or any path), run in order by ``python sweeps/run.py --campaign NAME`` into one family of MLflow
experiments (``NAME-SWEEP``), and resumed where they stopped with ``--resume``.

A campaign file::

    description = "what the campaign reproduces"

    [defaults]          # options every sweep takes unless it sets its own
    profile = "quick"
    seeds = 3

    [[sweep]]
    name = "table4"     # the experiment is CAMPAIGN-NAME
    suite = "metaworld"
    tasks = ["door-open", "hammer"]   # or "all"; default: the sweep's default (minari: ids)
    algos = ["preforl", "bc"]
    ablation = "none"
    set = { policy = "gaussian" }     # --set name=value
    grid = { sigma = [0.005, 0.01] }  # --grid name=v1,v2
    # or a search (sweeps/search/plan.py): search = "random" | "optuna", space = { sigma =
    # "loguniform:0.005:0.08", hidden = "choice:256,256;1024,1024" }, num_samples = 20,
    # max_concurrent, search_seed, objective = "mean" | "iqm", scheduler = "asha",
    # grace_period, reduction_factor
    eval_episodes = 50
    until_decided = true  # --until-decided: seeds added in rounds where a verdict is open,
    max_seeds = 10        # up to --max-seeds (sweeps/rounds.py)
    note = "why this sweep is here"

Every sweep's options are the ones ``sweeps/run.py`` takes; a file with an unknown key, suite or
task, or a sweep that fails validation, is refused before anything starts, naming the file, the
sweep and the key.
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from preforl.catalog import SuiteSpec, get_spec
from preforl.errors import ConfigError, PreforlError

if TYPE_CHECKING:
    from mlflow import MlflowClient

    from sweeps.space import TrialSpec

__all__ = ["CAMPAIGNS_DIR", "Campaign", "CampaignArchive", "CampaignState", "CampaignSweep",
           "load_campaign"]

CAMPAIGNS_DIR = Path(__file__).resolve().parent / "campaigns"
_TOP_KEYS = {"description", "defaults", "sweep"}
# A search's options (sweeps/search/plan.py), as --search, --num-samples, ...; space is a table
_SEARCH_KEYS = ("search", "space", "num_samples", "max_concurrent", "search_seed", "objective",
                "scheduler", "grace_period", "reduction_factor")
_SWEEP_KEYS = {"name", "suite", "tasks", "algos", "ablation", "seeds", "profile", "set", "grid",
               "eval_episodes", "note", "until_decided", "max_seeds", *_SEARCH_KEYS}


@dataclass(frozen=True)
class CampaignSweep:
    name: str
    experiment: str  # CAMPAIGN-NAME: the sweep's MLflow experiment and Ray storage folder
    argv: list[str]  # the sweep's options as sweeps/run.py takes them
    note: str

    @property
    def suite(self) -> str:
        return self.argv[self.argv.index("--suite") + 1]


@dataclass(frozen=True)
class Campaign:
    name: str
    path: Path
    description: str
    sweeps: list[CampaignSweep]

    @property
    def experiments(self) -> list[str]:
        return [sweep.experiment for sweep in self.sweeps]

    def in_order(self, experiments: Iterable[str]) -> list[str]:
        """Those of ``experiments`` that are the campaign's, in the campaign's order."""
        wanted = set(experiments)
        return [experiment for experiment in self.experiments if experiment in wanted]

    def select(self, only: str | None) -> list[CampaignSweep]:
        """The sweeps ``--only NAME,...`` names (every sweep without it)."""
        if not only:
            return list(self.sweeps)
        names = [name for name in only.split(",") if name]
        by_name = {sweep.name: sweep for sweep in self.sweeps}
        unknown = [name for name in names if name not in by_name]
        if unknown or not names:
            raise ConfigError(f"--only {only}: no sweep {', '.join(unknown) or '(none named)'} "
                              f"in {self.path}; its sweeps: {', '.join(by_name)}")
        return [sweep for sweep in self.sweeps if sweep.name in names]


def load_campaign(name_or_path: str) -> Campaign:
    """The campaign ``sweeps/campaigns/NAME.toml``, or the file at a path ending in .toml."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = CAMPAIGNS_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in CAMPAIGNS_DIR.glob("*.toml"))
        raise ConfigError(f"no campaign {name_or_path!r} ({path} does not exist); campaigns: "
                          f"{', '.join(known)}, or pass the path of a .toml file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML ({error})") from None
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown key {', '.join(unknown)}; a campaign file has "
                          f"{', '.join(sorted(_TOP_KEYS))}")
    defaults = data.get("defaults", {})
    _check_keys(path, "[defaults]", defaults, _SWEEP_KEYS - {"name", "note"})
    sweeps = data.get("sweep", [])
    if not sweeps:
        raise ConfigError(f"{path}: no [[sweep]] tables; a campaign runs at least one sweep")
    campaign = path.stem
    seen: set[str] = set()
    parsed = []
    for index, options in enumerate(sweeps, 1):
        label = f"sweep {options.get('name', f'#{index}')!r}"
        _check_keys(path, label, options, _SWEEP_KEYS)
        name = options.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{path}: {label}: needs name = \"...\" (it names the experiment)")
        if name in seen:
            raise ConfigError(f"{path}: {label}: the name is used twice")
        seen.add(name)
        merged = {**defaults, **options}
        try:
            argv = _argv(merged)
        except PreforlError as error:
            raise ConfigError(f"{path}: {label}: {error}") from None
        parsed.append(CampaignSweep(name, f"{campaign}-{name}", argv, str(merged.get("note", ""))))
    return Campaign(campaign, path, str(data.get("description", "")), parsed)


def _check_keys(path: Path, label: str, options: dict[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ConfigError(f"{path}: {label}: unknown key {', '.join(unknown)}; valid keys: "
                          f"{', '.join(sorted(allowed))}")


def _argv(options: dict[str, Any]) -> list[str]:
    """A sweep's options as the sweeps/run.py arguments they stand for."""
    if "suite" not in options:
        raise ConfigError("needs suite = \"...\"")
    suite = get_spec(str(options["suite"]))
    argv = ["--suite", suite.name]
    tasks = options.get("tasks")
    if tasks is not None:
        tasks = _tasks(suite, tasks)
        argv += ["--tasks", ",".join(tasks)]
    if "algos" in options:
        argv += ["--algos", ",".join(_strings("algos", options["algos"]))]
    for key in ("ablation", "profile"):
        if key in options:
            argv += [f"--{key}", str(options[key])]
    if "until_decided" in options:
        if not isinstance(options["until_decided"], bool):
            raise ConfigError(f"key until_decided must be true or false, got "
                              f"{options['until_decided']!r}")
        argv += ["--until-decided"] if options["until_decided"] else []
    for key in ("seeds", "eval_episodes", "max_seeds"):
        if key in options:
            if not isinstance(options[key], int) or isinstance(options[key], bool):
                raise ConfigError(f"key {key} must be a whole number, got "
                                  f"{options[key]!r}")
            argv += [f"--{key.replace('_', '-')}", str(options[key])]
    argv += _search_argv(options)
    for key, flag in (("set", "--set"), ("grid", "--grid")):
        table = options.get(key, {})
        if not isinstance(table, dict):
            raise ConfigError(f"key {key} must be a table, e.g. "
                              f"{key} = {{ sigma = 0.01 }}")
        for name, value in table.items():
            if key == "grid":
                if not isinstance(value, list) or not value:
                    raise ConfigError(f"key grid.{name} must be a list of "
                                      f"values, e.g. [0.005, 0.01]")
                joiner = ";" if name == "hidden" else ","
                argv += [flag, f"{name}={joiner.join(_value(v) for v in value)}"]
            else:
                argv += [flag, f"{name}={_value(value)}"]
    return argv


def _search_argv(options: dict[str, Any]) -> list[str]:
    """A sweep's search keys as sweeps/run.py arguments (checked there, before anything runs)."""
    argv = []
    for key in ("search", "objective", "scheduler"):
        if key in options:
            if not isinstance(options[key], str):
                raise ConfigError(f"key {key} must be a string, got {options[key]!r}")
            argv += [f"--{key}", options[key]]
    for key in ("num_samples", "max_concurrent", "search_seed", "grace_period",
                "reduction_factor"):
        if key in options:
            value = options[key]
            whole = key != "reduction_factor"
            if isinstance(value, bool) or not isinstance(value, int if whole else int | float):
                raise ConfigError(f"key {key} must be a {'whole ' if whole else ''}number, got "
                                  f"{value!r}")
            argv += [f"--{key.replace('_', '-')}", str(value)]
    space = options.get("space", {})
    if not isinstance(space, dict) or not all(isinstance(v, str) for v in space.values()):
        raise ConfigError("key space must be a table of distributions, e.g. space = { sigma = "
                          "\"loguniform:0.005:0.08\" }")
    for name, dist in space.items():
        argv += ["--space", f"{name}={dist}"]
    return argv


def _tasks(suite: SuiteSpec, value: Any) -> list[str]:
    """A sweep's ``tasks``: "all" (the suite's list) or the names of tasks of the suite (for
    minari, of datasets on disk)."""
    tasks = None if value == "all" else _strings("tasks", value)
    try:
        tasks = list(suite.listed_tasks()) if tasks is None else tasks
        for task in tasks:
            suite.check_task(task)
    except PreforlError as error:
        raise ConfigError(f"key tasks: {error}") from None
    return tasks


def _strings(key: str, value: Any) -> list[str]:
    if isinstance(value, str):
        return [v for v in value.split(",") if v]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"key {key} must be a list of names")
    return list(value)


def _value(value: Any) -> str:
    """A TOML value as --set/--grid text: lists are hidden sizes (256,256), inf stays inf."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return str(value)


class CampaignState:
    """Which of a campaign's sweeps have finished (``STORAGE/CAMPAIGN.campaign.json``)."""

    def __init__(self, storage: Path, campaign: str) -> None:
        self.path = storage / f"{campaign}.campaign.json"

    @property
    def exists(self) -> bool:
        return self.path.exists()

    def finished(self) -> list[str]:
        if not self.path.exists():
            return []
        return list(json.loads(self.path.read_text())["finished"])

    def mark_finished(self, experiment: str) -> None:
        finished = self.finished()
        if experiment not in finished:
            finished.append(experiment)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps({"finished": finished}, indent=1) + "\n")
        tmp.replace(self.path)


class CampaignArchive:
    """The sweeps' MLflow runs as text files beside the campaign's report
    (``REPORT_DIR/runs/EXPERIMENT.jsonl``, ``tracking.archive``): rewritten as each trial ends
    (the sweep caught while it runs) and when the sweep finishes (complete). Committed with the
    report, they outlive the machine: ``--resume`` on a new one (an empty store, no Ray
    storage) restores them into the store, counts the complete ones as finished sweeps, and
    runs of the others only the trials that had not finished."""

    def __init__(self, report_dir: Path) -> None:
        from tracking.archive import archive_folder

        self.folder = archive_folder(report_dir)

    def experiments(self, campaign: Campaign, *, complete: bool = False) -> list[str]:
        """The campaign's archived experiments (only the finished sweeps' if ``complete``)."""
        from tracking.archive import archive_is_complete, archive_path

        return [e for e in campaign.experiments if archive_path(self.folder, e).is_file()
                and (not complete or archive_is_complete(archive_path(self.folder, e)))]

    def sync(self, campaign: Campaign, state: CampaignState, tracking_uri: str) -> list[str]:
        """The campaign's finished sweeps (``finished``), after restoring into the store the
        archived sweeps it lacks and archiving the finished ones not yet archived complete
        (finished before archives were kept)."""
        from tracking.archive import archive_path, export_experiment, restore_experiment
        from tracking.mlflow_logger import TrackingError, make_client

        client = make_client(tracking_uri)
        for experiment in self.experiments(campaign):
            if restore_experiment(client, archive_path(self.folder, experiment)):
                print(f"campaign {campaign.name}: {experiment} restored into the store from "
                      f"{archive_path(self.folder, experiment)}", flush=True)
        complete = self.experiments(campaign, complete=True)
        for experiment in state.finished():
            if experiment in campaign.experiments and experiment not in complete:
                try:
                    export_experiment(client, experiment, self.folder, complete=True)
                except TrackingError as error:  # the store lost it; Ray's state still counts
                    print(f"campaign {campaign.name}: {experiment} not archived: {error}",
                          file=sys.stderr, flush=True)
        return self.finished(campaign, state)

    def trials_left(self, experiment: str, trials: list[TrialSpec],
                    client: MlflowClient | None) -> list[TrialSpec]:
        """The trials of a sweep whose runs neither the store (``client``; None: no store to
        read) nor the sweep's archive holds FINISHED: those a resume still has to run. Reads
        only."""
        from tracking.archive import archive_path, archived_finished_trials, finished_trials

        done = finished_trials(client, experiment) if client is not None else set()
        path = archive_path(self.folder, experiment)
        if path.is_file():
            done |= archived_finished_trials(path)
        return [trial for trial in trials if trial.key not in done]

    def finished(self, campaign: Campaign, state: CampaignState) -> list[str]:
        """The campaign's finished sweeps as a resume would count them, without restoring
        anything (``sync`` restores): those the Ray state marks and those archived complete."""
        return campaign.in_order([*state.finished(), *self.experiments(campaign, complete=True)])

    def save(self, sweep: CampaignSweep, tracking_uri: str) -> Path:
        """Archives a sweep that has just finished."""
        from tracking.archive import export_experiment
        from tracking.mlflow_logger import make_client

        return export_experiment(make_client(tracking_uri), sweep.experiment, self.folder,
                                 complete=True)
