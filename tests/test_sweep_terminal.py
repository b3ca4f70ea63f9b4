"""What a sweep's terminal shows: its first line with an estimate from what this machine knows,
a live line per trial when it changes (Tune's tables and per-result dumps in driver.log), and
closing lines that say what the table means. The live view and the notes without Ray; one
small sweep as a new user runs it, in a subprocess with its own local Ray."""

import io
import pickle
import subprocess
import sys
from types import SimpleNamespace

import pytest

from sweeps import estimate, live
from sweeps.cli import parser
from sweeps.describe import CAMPAIGN_RESULTS, start_line, table_notes
from sweeps.live import LiveView, driver_log
from sweeps.plan import plan_sweep
from tests.conftest import ROOT, driver_env
from tests.test_sweeps import LOCAL

SWEEP = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick", "--seeds", "1",
         "--experiment", "view"]


def trials_of(argv):
    args = parser().parse_args(argv)
    plan = plan_sweep(args)
    return args, plan


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_the_live_view_prints_a_line_per_trial_when_it_changes_at_most_every_interval(
        tmp_path, capsys, monkeypatch):
    _, plan = trials_of(SWEEP)
    bc, preforl = sorted(plan.trials, key=lambda t: t.algo)
    clock = Clock()
    monkeypatch.setattr(live.time, "monotonic", clock)
    view = LiveView(plan.trials, {t.key: 3000 for t in plan.trials}, interval=30)
    one, two = (SimpleNamespace(config={"spec": t.as_dict()}, status="RUNNING", last_result={},
                                error_file=None) for t in (bc, preforl))
    trials = [one, two]
    view.on_trial_start(0, trials, one)
    view.on_step_end(0, trials)  # outside driver_log (--verbose): Tune's table is the view
    assert capsys.readouterr().out == ""
    error = tmp_path / "error.txt"
    error.write_text("Traceback (most recent call last):\nValueError: seed 1 is broken\n")
    with driver_log(tmp_path / "driver.log", "=== header\n"):
        print("Result for metaworld-button-press-bc-seed0: ...")  # Tune's, to the log
        view.on_trial_start(0, trials, one)
        view.on_step_end(0, trials)  # the first change prints at once, under the header
        clock.now = 5
        one.last_result = {"step": 1000, "eval/score": 40.0, "train/pair_weight": 0.912,
                           "time_total_s": 100.0}
        view.on_trial_result(0, trials, one, one.last_result)
        view.on_trial_start(0, trials, two)
        view.on_step_end(0, trials)  # 5 s after the last lines: they wait
        clock.now = 31
        view.on_step_end(0, trials)
        clock.now = 62
        view.on_step_end(0, trials)  # nothing changed since
        clock.now = 70
        one.status = "TERMINATED"
        one.last_result = {**one.last_result, "step": 3000, "eval/score": 50.0}
        view.on_trial_complete(0, trials, one)
        two.status, two.error_file = "ERROR", str(error)
        view.on_trial_error(0, trials, two)
        view.on_experiment_end(trials)  # the last changes, whatever the interval
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["elapsed", "ended", "task", "algo", "seed", "status", "step",
                                "score", "pair", "weight", "left"]
    assert [line.split() for line in lines[1:]] == [
        ["0:00", "0/2", "button-press", "bc", "0", "RUNNING", "-", "-", "-", "-"],
        ["0:31", "0/2", "button-press", "bc", "0", "RUNNING", "1000/3000", "40.0", "0.91", "~3",
         "min"],
        ["0:31", "0/2", "button-press", "preforl", "0", "RUNNING", "-", "-", "-", "-"],
        ["1:10", "2/2", "button-press", "bc", "0", "TERMINATED", "3000/3000", "50.0", "0.91",
         "-"],
        ["1:10", "2/2", "button-press", "preforl", "0", "ERROR", "-", "-", "-", "-", "FAILED:",
         "ValueError:", "seed", "1", "is", "broken"]]
    assert lines[0].index("status") == lines[1].index("RUNNING") == lines[4].index("TERMINATED")
    log = (tmp_path / "driver.log").read_text()
    assert log.startswith("=== header\nResult for metaworld-button-press-bc-seed0")
    assert "RUNNING" not in log
    # Tune pickles it with the sweep: what it printed is not kept
    again = pickle.loads(pickle.dumps(view))
    assert again.fixed == view.fixed and not again._printed and not again._header


def test_the_log_takes_rays_log_lines_and_the_terminal_keeps_the_projects_warnings(
        tmp_path, capsys):
    import logging

    import ray  # noqa: F401  (its handler of the ray loggers, made at import)

    # Ray's handler; pytest's own capture sits on the ray loggers too (they do not propagate)
    (handler,) = [h for h in logging.getLogger("ray").handlers
                  if type(h).__module__.partition(".")[0] == "ray"]
    stream = handler.stream
    captures = [h for h in logging.getLogger("ray").handlers
                if isinstance(getattr(h, "stream", None), io.StringIO)]
    with driver_log(tmp_path / "driver.log", ""):
        print("Result for ...")
        logging.getLogger("ray.tune.tune").warning("Trials did not complete: [x]")
        logging.getLogger("tracking.outbox").warning("MLflow tracking server http://x does not "
                                                     "answer; queueing writes")
    assert handler.stream is stream  # given back
    # a capture in memory keeps its stream and, where it sits on several loggers, gets it back
    assert captures and all(isinstance(h.stream, io.StringIO) for h in captures)
    captured = capsys.readouterr()
    assert captured.err == "MLflow tracking server http://x does not answer; queueing writes\n"
    assert captured.out == ""
    log = (tmp_path / "driver.log").read_text()
    assert log.startswith("Result for ...\n") and "Trials did not complete: [x]" in log
    assert "does not answer" not in log


def test_a_handler_on_two_loggers_writes_to_the_log_once_and_gets_its_stream_back(
        tmp_path, capsys):
    import logging

    shared = logging.StreamHandler(sys.stderr)
    loggers = [logging.getLogger(f"preforl_test_two.{name}") for name in ("a", "b")]
    for logger in loggers:
        logger.propagate = False
        logger.addHandler(shared)
    try:
        with driver_log(tmp_path / "driver.log", ""):
            loggers[0].warning("from a")
            loggers[1].warning("from b")
        assert shared.stream is sys.stderr
        loggers[0].warning("after")
    finally:
        for logger in loggers:
            logger.removeHandler(shared)
    assert (tmp_path / "driver.log").read_text() == "from a\nfrom b\n"
    assert capsys.readouterr().err == "after\n"


def test_the_notes_say_what_a_cell_is_and_which_tasks_are_at_a_bound():
    _, plan = trials_of([*SWEEP[:3], "door-open,button-press,hammer", *SWEEP[4:]])
    scores = {("door-open", "bc"): 100.0, ("door-open", "preforl"): 98.5,
              ("button-press", "bc"): 100.0, ("button-press", "preforl"): 90.0,
              ("hammer", "bc"): 0.0, ("hammer", "preforl"): 1.0}
    rows = [(t, {"eval/score": scores[t.task, t.algo]}, None) for t in plan.trials]
    notes = table_notes(rows, "metaworld")
    assert notes[0].startswith("Each cell: the final eval/score of a setting's trials, mean ± "
                               "std over its seeds")
    assert notes[1].startswith("door-open: every run scored within 2 points of the score's "
                               "maximum 100, so it tells nothing about which setting is better")
    assert notes[1].endswith(f"the comparisons that do are the campaign's, in {CAMPAIGN_RESULTS}")
    assert notes[2].startswith("hammer: every run scored within 2 points of the score's minimum 0")
    assert len(notes) == 3 and CAMPAIGN_RESULTS.exists()
    # a failed run has no score: the runs that finished decide
    failed = [(t, m, "error" if (t.task, t.algo) == ("door-open", "bc") else None)
              for t, m, _ in rows]
    assert table_notes(failed, "metaworld")[1].startswith("door-open: every run")
    # a suite the campaign has no sweep of: no pointer to it
    assert table_notes(rows, "minari")[1].endswith("(the claims give no verdict at a bound)")
    # on the claims' scale: 1.5 goals an episode is most of the paper's PREFORL on umaze, far
    # from the floor of 0 goals
    _, maze = trials_of(["--suite", "maze2d", "--tasks", "umaze", "--profile", "quick"])
    assert table_notes([(t, {"eval/score": 1.5}, None) for t in maze.trials], "maze2d") == \
        notes[:1]


def test_the_first_line_estimates_from_what_is_known_and_never_probes(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFORL_CACHE", str(tmp_path / "cache"))
    args, plan = trials_of(SWEEP)
    probes = []
    monkeypatch.setattr(estimate, "_time", lambda *a, **k: probes.append(a))
    assert start_line(plan, args, 2) == (
        "sweep view: 2 trials; no time estimate: a kind of its trials has neither run nor been "
        "probed on this machine (the same command with --dry-run probes it)")
    assert not probes and not (tmp_path / "cache").exists()
    monkeypatch.setattr(estimate, "calibrate",
                        lambda *a: estimate.Calibration(0.01, 1.0, 0.0, "observed"))
    line = start_line(plan, args, 2)
    assert line.startswith("sweep view: 2 trials, 2 at a time: about ")
    assert line.endswith(" (estimated on this machine: 2 from finished trials of their kind)")


def test_a_small_sweep_says_what_matters_and_logs_the_rest(tmp_path):
    """The sweep a new user runs first, smaller: its whole terminal (a subprocess, its own local
    Ray as sweeps/run.py starts it) is a few dozen lines, with neither Tune's per-result dumps
    nor its tables, nor the idle worker's SIGABRT; driver.log, which the lines name, has them."""
    storage = tmp_path / "ray"
    argv = [sys.executable, "sweeps/run.py", *LOCAL, "--algos", "bc", "--seeds", "1",
            "--storage", str(storage), "--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db",
            "--experiment", "quiet"]
    done = subprocess.run(argv, cwd=ROOT, env=driver_env(tmp_path), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=600)
    out = done.stdout
    assert done.returncode == 0, out[-3000:]
    lines = out.splitlines()
    print(f"\n[terminal] {len(lines)} lines")
    assert len(lines) < 60, out
    for noise in ("Result for", "Trial name", "Fatal Python error", "SIGABRT",
                  "across cluster", "== Status =="):
        assert noise not in out, noise
    log = storage / "quiet" / "driver.log"
    assert f"Tune's full output (its trial table, every result, errors' tracebacks): {log}" in out
    assert f"Ray results: {storage / 'quiet'} (Tune's full output: {log})" in out
    assert any(line.startswith("sweep quiet: 1 trial") for line in lines)
    header = next(line for line in lines if line.startswith("elapsed"))
    assert header.split()[2:] == ["task", "algo", "seed", "status", "step", "score", "pair",
                                  "weight", "left"]
    assert any("TERMINATED" in line and "20/20" in line for line in lines)
    assert "| button-press | bc | - |" in out and "Each cell: the final eval/score" in out
    text = log.read_text()
    assert "Result for metaworld-button-press-bc-seed0:" in text and "Trial name" in text
    assert "the trials' own output is in " in text.splitlines()[1]


@pytest.fixture(autouse=True)
def _no_terminal_left():
    """Each test leaves no terminal registered (driver_log restores it)."""
    yield
    assert not live._TERMINAL
