"""The sweep service before and around Ray: grids expanded, every bad input refused before
Ray starts, and the MLflow callback's resume and replay rules (no Ray). The sweeps on local
Ray are in tests/test_sweeps.py."""

import json
import logging
import os
import subprocess
import sys

import pytest

from preforl.catalog import SUITES
from preforl.errors import ConfigError
from preforl.suites import get_suite
from sweeps.run import main
from sweeps.space import ABLATIONS, expand_trials, parse_grids
from tests.conftest import ROOT, project_records, sweep_runs


# -- search spaces ----------------------------------------------------------------------------
def test_ablation_grids_cross_tasks_algos_and_seeds():
    suite = get_suite("metaworld")
    trials = expand_trials(suite, tasks=["door-open", "hammer"], algos=["preforl", "bc"], seeds=3,
                           profile="quick", ablation="sigma", overrides={}, grids={})
    assert len(trials) == 2 * 2 * 6 * 3
    assert len({t.key for t in trials}) == len(trials)
    assert trials[0].key == "metaworld-door-open-preforl-sigma=0.005-seed0"
    assert {t.values["sigma"] for t in trials} == {0.005, 0.01, 0.02, 0.03, 0.05, 0.08}
    k = expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="paper",
                      ablation="k", overrides={}, grids={})
    assert [(t.values["k"], t.values["window"]) for t in k] == [(20, 200), (50, 200), (100, 200),
                                                               (150, 200)]
    assert "window" not in k[0].swept  # fixed at 200, not part of the name
    ratio = expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="quick",
                          ablation="ratio", overrides={}, grids=parse_grids(["alpha=0.1,1"]))
    assert len(ratio) == 8 and ratio[-1].key.endswith("ratio=inf-alpha=1-seed0")


def test_a_sweep_stopped_part_way_leaves_its_compared_settings_balanced():
    """Trials are listed seed by seed within a task, every (grid value, algo) of a seed together:
    every prefix of the list, which is what a stopped sweep has finished when trials run in
    order, gives each setting of a task the same number of seeds, give or take one."""
    suite = get_suite("metaworld")
    trials = expand_trials(suite, tasks=["door-open", "hammer"], algos=["preforl", "bc"], seeds=3,
                           profile="quick", ablation="lambda", overrides={}, grids={})
    assert [t.key for t in trials[:3]] == ["metaworld-door-open-preforl-lam=0.25-seed0",
                                           "metaworld-door-open-bc-lam=0.25-seed0",
                                           "metaworld-door-open-preforl-lam=0.5-seed0"]
    settings = {(t.algo, t.values["lam"]) for t in trials}
    assert len(settings) == 6
    for done in range(1, len(trials) + 1):
        for task in ("door-open", "hammer"):
            seeds = [sum(t.task == task and (t.algo, t.values["lam"]) == setting
                         for t in trials[:done]) for setting in settings]
            assert max(seeds) - min(seeds) <= 1, (done, task, seeds)
    assert [t.task for t in trials] == ["door-open"] * 18 + ["hammer"] * 18


def test_tune_state_trials_are_put_in_plan_order_and_the_rest_of_the_file_kept(tmp_path):
    """The state file's layout as Ray Tune 2.61 writes it: ``trial_data`` holds [trial JSON,
    runtime JSON] pairs; the sweep's spec key is in the trial's config."""
    from sweeps.tune_state import put_trials_in_plan_order

    def trial(key):
        return [json.dumps({"trial_id": key, "config": {"spec": {"key": key}}}), "{}"]

    plan = ["s0-preforl", "s0-bc", "s1-preforl", "s1-bc"]
    saved = {"trial_data": [trial(k) for k in ("s1-bc", "gone", "s0-bc", "s1-preforl",
                                               "s0-preforl")],
             "runner_data": {"_earliest_stopping_actor": float("inf")}, "stats": {"t": 1}}
    path = tmp_path / "experiment_state-2026-12-22_03-08-22.json"
    path.write_text(json.dumps(saved))
    put_trials_in_plan_order(tmp_path, plan)
    state = json.loads(path.read_text())
    assert [json.loads(t[0])["trial_id"] for t in state["trial_data"]] == [*plan, "gone"]
    assert {k: v for k, v in state.items() if k != "trial_data"} == {
        k: v for k, v in saved.items() if k != "trial_data"}
    written = path.stat().st_mtime_ns
    os.utime(path, ns=(written - 10**9, written - 10**9))
    put_trials_in_plan_order(tmp_path, plan)  # in order already: not written again
    assert path.stat().st_mtime_ns == written - 10**9
    unknown = tmp_path / "experiment_state-2026-12-22_03-09-00.json"
    unknown.write_text(json.dumps({"trial_data": [["not json", "{}"]]}))
    put_trials_in_plan_order(tmp_path, plan)  # a layout it does not know: left alone
    assert json.loads(unknown.read_text()) == {"trial_data": [["not json", "{}"]]}
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name, unknown.name]


class FakeTuner:
    """A tuner whose ``fit`` raises ``error`` (or returns its results), as Tune 2.61's does
    when the memory monitor kills a trial's actor: a RuntimeError raised from the
    OutOfMemoryError (``ray.air.execution._internal.actor_manager``)."""

    def __init__(self, error=None):
        self.error, self.fits = error, 0

    def fit(self):
        self.fits += 1
        if self.error is None:
            return ["results"]
        raise self.error


def memory_kill():
    from ray.exceptions import OutOfMemoryError

    try:
        try:
            raise OutOfMemoryError("Task was killed due to the node running low on memory.")
        except OutOfMemoryError as kill:
            raise RuntimeError(f"Caught unexpected exception: {kill}") from kill
    except RuntimeError as error:
        return error


def test_a_memory_kill_resumes_the_sweep_from_tunes_state_and_other_errors_end_it(
        tmp_path, capsys):
    from sweeps.tune_state import fit_through_memory_kills, killed_for_memory

    assert killed_for_memory(memory_kill()) and not killed_for_memory(RuntimeError("other"))
    (tmp_path / "experiment_state-2026-12-24_19-00-00.json").write_text("{}")
    restores = []

    def restore():
        restores.append(FakeTuner())
        return restores[-1]

    killed = FakeTuner(memory_kill())
    assert fit_through_memory_kills(killed, restore, tmp_path, max_failures=2) == (["results"], True)
    assert killed.fits == 1 and [t.fits for t in restores] == [1]
    assert "memory monitor killed a trial" in capsys.readouterr().err
    fine = FakeTuner()
    assert fit_through_memory_kills(fine, restore, tmp_path, max_failures=2) == (["results"], False)
    assert len(restores) == 1  # no kill, no restore

    def killed_again():
        restores.append(FakeTuner(memory_kill()))
        return restores[-1]

    restores.clear()
    with pytest.raises(RuntimeError):  # the kill after the last retry ends the sweep
        fit_through_memory_kills(FakeTuner(memory_kill()), killed_again, tmp_path, max_failures=2)
    assert len(restores) == 2
    with pytest.raises(RuntimeError, match="other"):  # any other error ends it at once
        fit_through_memory_kills(FakeTuner(RuntimeError("other")), restore, tmp_path, max_failures=2)
    assert len(restores) == 2
    unsaved = tmp_path / "unsaved"
    unsaved.mkdir()
    with pytest.raises(RuntimeError):  # killed before Tune saved a state: nothing to resume
        fit_through_memory_kills(FakeTuner(memory_kill()), restore, unsaved, max_failures=2)
    assert len(restores) == 2


def test_grid_and_set_values_are_validated_before_anything_runs():
    suite = get_suite("metaworld")
    with pytest.raises(ConfigError, match="lam must be in"):
        expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="quick",
                      ablation="none", overrides={}, grids=parse_grids(["lam=0.5,2"]))
    with pytest.raises(ConfigError, match="both swept and fixed"):
        expand_trials(suite, tasks=["hammer"], algos=["preforl"], seeds=1, profile="quick",
                      ablation="lambda", overrides={"lam": "0.5"}, grids={})


def test_missing_published_datasets_fail_before_ray_starts(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    assert main(["--suite", "adroit", "--tasks", "pen-human,door-expert",
                 "--storage", str(tmp_path / "ray")]) == 2
    err = capsys.readouterr().err
    assert "2 Minari dataset(s) of this sweep are not on disk" in err
    assert str(tmp_path / "datasets") in err
    assert ("minari download D4RL/door/expert-v2 && minari download D4RL/pen/human-v2") in err
    assert not (tmp_path / "ray").exists()


def test_unwritable_report_dir_fails_before_ray_starts(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")  # a folder under a file cannot be made, even by root
    assert main(["--suite", "metaworld", "--storage", str(tmp_path / "ray"),
                 "--report-dir", str(blocker / "report")]) == 2
    assert f"cannot create --report-dir {blocker / 'report'}" in capsys.readouterr().err


@pytest.mark.parametrize("argv, fragment", [
    (["--suite", "metaworld", "--tasks", "dance"], "unknown task 'dance'"),
    (["--suite", "metaworld", "--seeds", "0"], "--seeds must be >= 1"),
    (["--suite", "metaworld", "--algos", "dqn"], "unknown algo dqn"),
    (["--suite", "metaworld", "--set", "sigmaa=1"], "unknown hyperparameter sigmaa"),
    (["--suite", "metaworld", "--grid", "seed=1,2"], "seed is set by --seeds, not --set or --grid"),
    (["--suite", "metaworld", "--set", "algo=bc"], "algo is set by --algos, not --set or --grid"),
    (["--suite", "metaworld", "--tracking-uri", "http://127.0.0.1:9"],
     "cannot reach the MLflow tracking server"),
    (["--suite", "metaworld", "--tracking-uri", "./mlruns"],
     "--tracking-uri ./mlruns: MLflow 3 keeps runs in a database or behind a server"),
    (["--suite", "metaworld", "--tracking-uri", "file:///tmp/mlruns"], "use sqlite:///PATH"),
    (["--suite", "metaworld", "--tracking-uri", "foo://bar"], "http(s)://HOST:PORT"),
])
def test_bad_input_fails_before_any_trial(argv, fragment, capsys, tmp_path):
    assert main([*argv, "--storage", str(tmp_path / "ray")]) == 2
    assert fragment in capsys.readouterr().err


@pytest.mark.parametrize("option, value, fragment", [
    ("--cpus-per-trial", "0", "must be >= 1, got 0"), ("--eval-workers", "-1", "must be >= 0"),
    ("--eval-workers", "x", "must be a whole number, got 'x'"), ("--num-cpus", "0", "must be >= 1"),
    ("--gpus-per-trial", "-1", "must be >= 0"),
    ("--gpus-per-trial", "1.5", "must be at most 1 or a whole number"),
    ("--max-failures", "-2", "must be >= 0"), ("--eval-episodes", "0", "must be >= 1"),
])
def test_bad_resource_counts_fail_before_ray_starts(option, value, fragment, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main(["--suite", "metaworld", option, value, "--storage", str(tmp_path / "ray")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert option in err and fragment in err
    assert not (tmp_path / "ray").exists()


@pytest.mark.parametrize("argv, choices", [(["--suite", "atari"], SUITES),
                                           (["--suite", "metaworld", "--ablation", "x"], ABLATIONS)])
def test_unknown_suite_or_ablation_lists_choices(argv, choices, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert argv[-2] in err and repr(argv[-1]) in err and all(c in err for c in choices)


def test_unreachable_ray_address(tmp_path):
    proc = subprocess.run(
        [sys.executable, "sweeps/run.py", "--suite", "metaworld", "--address", "127.0.0.1:1",
         "--storage", str(tmp_path / "ray"), "--tracking-uri", f"sqlite:///{tmp_path}/m.db"],
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "cannot connect to the Ray cluster at '127.0.0.1:1'" in proc.stderr


class FakeTrial:
    """What the MLflow callback reads of a Tune trial."""

    def __init__(self, spec):
        self.trial_id, self.config = "t0", {"spec": spec.as_dict()}

    def __str__(self):
        return self.config["spec"]["key"]


def test_a_callback_pickled_by_an_older_version_resumes_with_the_new_attributes(tmp_path):
    """``--resume`` unpickles the callback Tune saved at the sweep's start: one saved before
    ``description`` existed (as campaign cpu's first sweep was) still logs, with the default."""
    import pickle

    from sweeps.mlflow_callback import MlflowSweepCallback

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    saved = MlflowSweepCallback(uri, "old", "old", {"suite": "metaworld"}, description="x")
    state = saved.__getstate__()
    del state["description"], state["outage_timeout"]  # what an older version pickled
    old = object.__new__(MlflowSweepCallback)
    old.__dict__.update(state)
    restored = pickle.loads(pickle.dumps(old))
    assert restored.description == "" and restored.outage_timeout == 600.0
    spec = expand_trials(get_suite("metaworld"), tasks=["button-press"], algos=["bc"], seeds=1,
                         profile="quick", ablation="none", overrides={}, grids={})[0]
    restored._log_result(FakeTrial(spec), {"history": [{"step": 5, "train/loss": 0.5}]}, 1000)
    _, parent, kids = sweep_runs(uri, "old")
    assert parent.data.params["suite"] == "metaworld" and len(kids) == 1


def test_a_restored_sweeps_callbacks_log_where_the_resuming_command_says(tmp_path):
    """Tune restores a sweep with the callbacks it pickled at the start (``Tuner.restore``
    takes no new ones): restored while the new driver's callback is ``restoring``, they take
    its tracking URI, description and archive; restored otherwise, they keep their own."""
    from ray import tune

    from sweeps.mlflow_callback import MlflowSweepCallback

    def trainable(config):
        tune.report({"x": 1})

    first = MlflowSweepCallback(f"sqlite:///{tmp_path}/first.db", "s", "s", {"trials": 1})
    tune.Tuner(trainable, run_config=tune.RunConfig(  # saves tuner.pkl; starts no Ray
        name="s", storage_path=str(tmp_path / "ray"), callbacks=[first]))
    again = MlflowSweepCallback(f"sqlite:///{tmp_path}/again.db", "s", "s", {"trials": 1},
                                description="resumed", archive=tmp_path / "runs")

    def restored_callback():
        tuner = tune.Tuner.restore(str(tmp_path / "ray" / "s"), trainable)
        (callback,) = tuner._local_tuner.get_run_config().callbacks  # Tune's own, unpickled
        return callback

    with again.restoring():
        callback = restored_callback()
    assert (callback.tracking_uri, callback.description, callback.archive) == (
        again.tracking_uri, "resumed", tmp_path / "runs")
    assert callback._outbox.tracking_uri == again.tracking_uri
    spec = expand_trials(get_suite("metaworld"), tasks=["button-press"], algos=["bc"], seeds=1,
                         profile="quick", ablation="none", overrides={}, grids={})[0]
    callback._log_result(FakeTrial(spec), {"history": [{"step": 5, "train/loss": 0.5}]}, 1000)
    assert len(sweep_runs(again.tracking_uri, "s")[2]) == 1
    assert not (tmp_path / "first.db").exists()
    assert restored_callback().tracking_uri == first.tracking_uri  # not restoring: its own


@pytest.mark.parametrize("mlflow_level", [logging.INFO, logging.WARNING])
def test_a_replayed_report_adds_no_metric_points(tmp_path, caplog, monkeypatch, mlflow_level):
    """After a killed driver, a resumed trial reports steps its run already holds again (Tune's
    state is older than the MLflow record): one point per metric and step stays, and the project
    warns only of a conflicting value, whether MLflow's own INFO lines (a fresh store's "Creating
    initial MLflow database tables...") are on or off."""
    from sweeps.mlflow_callback import MlflowSweepCallback

    monkeypatch.setattr(logging.getLogger("mlflow"), "level", mlflow_level)

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    spec = expand_trials(get_suite("metaworld"), tasks=["button-press"], algos=["bc"], seeds=1,
                         profile="quick", ablation="none", overrides={}, grids={})[0]
    first = [{"step": 5, "train/loss": 0.5}, {"step": 10, "train/loss": 0.25, "eval/score": 1.0}]
    MlflowSweepCallback(uri, "replay", "replay", {})._log_result(
        FakeTrial(spec), {"history": first}, timestamp=1000)
    resumed = MlflowSweepCallback(uri, "replay", "replay", {})  # a new driver, --resume
    replay = [*first, {"step": 15, "train/loss": 0.125}]
    resumed._log_result(FakeTrial(spec), {"history": replay}, timestamp=2000)
    resumed._log_result(FakeTrial(spec), {"history": replay}, timestamp=3000)  # and once more
    assert not project_records(caplog)
    resumed._log_result(FakeTrial(spec), {"history": [{"step": 15, "train/loss": 9.0}]}, 4000)
    [conflict] = project_records(caplog)
    assert conflict.levelno == logging.WARNING
    assert "train/loss = 9.0 at step 15 again, 0.125 the first time" in conflict.getMessage()
    client, _, kids = sweep_runs(uri, "replay")
    history = {key: [(m.step, m.value) for m in client.get_metric_history(kids[0].info.run_id,
                                                                          key)]
               for key in ("train/loss", "eval/score")}
    assert history == {"train/loss": [(5, 0.5), (10, 0.25), (15, 0.125)],
                       "eval/score": [(10, 1.0)]}


def test_several_pairs_follow_one_set_or_grid():
    from sweeps.run import parser

    args = parser().parse_args(["--suite", "metaworld", "--set", "steps=5", "k=20", "--set",
                                "lam=1", "--grid", "sigma=0.01,0.02", "alpha=0.1,1"])
    assert args.set == ["steps=5", "k=20", "lam=1"]
    assert args.grid == ["sigma=0.01,0.02", "alpha=0.1,1"]
