"""The MLflow UI as a new user meets it: the link a sweep ends with opens its experiment on the
runs table, not on MLflow 3's GenAI page, with the trials' task, algo, seed and score in view;
the experiment is tagged as model training; the sweep's parent run says what the sweep is and
where its report is; a trial's run starts and ends when the trial does."""

import json
import os
import re
import shutil
import subprocess
import time
from types import SimpleNamespace

import pytest

from sweeps.cli import parser
from sweeps.describe import CampaignContext, sweep_callback, sweep_description
from sweeps.plan import plan_sweep
from tests.servers import mlflow_server  # noqa: F401
from tracking import schema
from tracking.mlflow_logger import experiment_id, make_client
from tracking.ui import RUNS_VIEW, experiment_link, ui_lines

SWEEP = ["--suite", "metaworld", "--tasks", "button-press", "--profile", "quick", "--seeds", "1",
         "--experiment", "ui-sweep"]
RUNS_QUERY = "runs?workflowType=machine_learning&viewStateShareKey=preforl-trials"
# without the saved view (a store that refuses it): the same order, the UI's own columns
ORDER_QUERY = "runs?workflowType=machine_learning&orderByKey=tags.%60mlflow.runName%60&orderByAsc=true"
GENAI_PAGE = "Send your first trace"  # the GenAI page's greeting, on an experiment with no trace


def log_sweep(tracking_uri, tmp_path):
    """Logs a two-trial sweep through the sweep's own callback and hooks, as Tune calls them
    (every trial reports an evaluation, then completes): returns the plan and the runs."""
    args = parser().parse_args(SWEEP)
    plan = plan_sweep(args)
    callback = sweep_callback(args, plan, tmp_path / "ray", tmp_path / "reports" / "ui-sweep",
                              tracking_uri)
    callback.setup()
    for spec in plan.trials:
        trial = SimpleNamespace(trial_id=spec.key, config={"spec": spec.as_dict()},
                                checkpoint=None)
        callback.on_trial_result(0, [], trial, {"history": [{"step": 10, "eval/score": 50.0}]})
        callback.on_trial_complete(0, [], trial)
    callback.on_experiment_end([])
    client = make_client(tracking_uri)
    experiment = client.get_experiment_by_name(plan.experiment)
    runs = client.search_runs([experiment.experiment_id])
    return plan, experiment, runs


def test_closing_lines_give_the_link_to_the_runs_table(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    plan, experiment, runs = log_sweep(uri, tmp_path)
    eid = experiment.experiment_id
    link = f"http://127.0.0.1:5000/#/experiments/{eid}/{RUNS_QUERY}"
    assert ui_lines(uri, ["ui-sweep"]).splitlines() == [
        f"MLflow: experiment 'ui-sweep' at {uri}",
        f"  mlflow ui --backend-store-uri {uri} --port 5000",
        f"  then open {link}",
        "  (with mlflow ui --port N, put N for 5000 in the link)"]
    assert f"  then open {link.replace(':5000', ':5001')}" in ui_lines(uri, ["ui-sweep"], 5001)
    # a campaign's list; a tracking server serves the UI at its own address
    assert ui_lines(uri, ["ui-sweep", "other"], heading="campaign c's experiments").splitlines()[
        2:4] == [f"  ui-sweep: {link}", "  other: (experiment not found there)"]
    assert experiment_link("http://mlflow:5000/", eid) == f"http://mlflow:5000/#/experiments/{eid}/{RUNS_QUERY}"
    assert experiment_link(uri, eid, view=False) == f"http://127.0.0.1:5000/#/experiments/{eid}/{ORDER_QUERY}"
    # the view the link opens, saved on the experiment as MLflow's UI saves one
    saved = json.loads(make_client(uri).get_experiment(eid).tags["mlflow.sharedViewState.preforl-trials"])
    assert saved["name"] == "trials: task, algo, seed, eval/score"
    assert json.loads(saved["state"]) == RUNS_VIEW

    assert experiment.tags[schema.EXPERIMENT_KIND] == schema.TRAINING_KIND
    client = make_client(uri)  # an experiment made before the tag existed gets it when found
    client.delete_experiment_tag(eid, schema.EXPERIMENT_KIND)
    assert experiment_id(client, "ui-sweep") == eid
    assert client.get_experiment(eid).tags[schema.EXPERIMENT_KIND] == schema.TRAINING_KIND

    (parent,) = [r for r in runs if schema.SWEEP in r.data.tags]
    description = parent.data.tags[schema.DESCRIPTION]
    report = tmp_path / "reports" / "ui-sweep"
    assert description.startswith("Sweep `ui-sweep`: 2 trials of bc, preforl on metaworld "
                                  "(button-press), profile `quick`, ablation `none`.")
    assert f"`{report / 'report.html'}`" in description
    assert (f"    python -m tracking.report --tracking-uri {uri} --experiment ui-sweep --out "
            f"{report}") in description
    kids = [r for r in runs if schema.TRIAL_KEY in r.data.tags]
    assert sorted(r.info.run_name for r in kids) == [t.key for t in sorted(plan.trials,
                                                                         key=lambda t: t.key)]
    for run in kids:  # what the README's filters use
        assert {"suite", "task", "algo", "ablation", "seed", "profile"} <= set(run.data.tags)


def test_a_campaigns_sweep_says_which_campaign_and_why(tmp_path):
    args = parser().parse_args(SWEEP)
    plan = plan_sweep(args)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    campaign = CampaignContext("tiny", ["tiny-a", "tiny-b"], tmp_path / "campaign",
                               note="the σ grid, after the baseline")
    description = sweep_description(plan, args, tmp_path / "reports", uri, campaign)
    assert (f"Part of campaign `tiny`, whose report over all its sweeps is "
            f"`{tmp_path / 'campaign' / 'report.html'}`") in description
    assert (f"    python -m tracking.report --tracking-uri {uri} --experiment tiny-a --experiment "
            f"tiny-b --out {tmp_path / 'campaign'}") in description
    assert description.endswith("Why this sweep (the campaign file's note): the σ grid, after the "
                                "baseline")
    without = sweep_description(plan, args, tmp_path / "reports", uri,
                                CampaignContext("tiny", ["tiny-a"], tmp_path / "campaign"))
    assert "Why this sweep" not in without


def test_a_trials_run_starts_and_ends_when_the_trial_does(tmp_path, monkeypatch):
    """Not at its first report (Tune's trial time includes the dataset's load and the steps
    before it) nor when its checkpoint is uploaded: MLflow's Duration is the trial's. A driver
    that resumes the trial later finds the run again, its start kept."""
    from sweeps import mlflow_callback

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = parser().parse_args([*SWEEP, "--algos", "bc"])
    plan = plan_sweep(args)
    (spec,) = plan.trials
    trial = SimpleNamespace(trial_id=spec.key, config={"spec": spec.as_dict()}, checkpoint=None)
    times = iter([1_000_000, 1_500_000, 2_000_000, 3_000_000, 4_000_000])
    monkeypatch.setattr(mlflow_callback, "_now_ms", lambda: next(times))
    for resumed in (False, True):
        callback = sweep_callback(args, plan, tmp_path / "ray", tmp_path / "reports", uri)
        callback.setup()
        callback.on_trial_start(0, [], trial)
        if not resumed:
            callback.on_trial_result(0, [], trial, {"history": [{"step": 10, "eval/score": 5.0}]})
        callback.on_trial_complete(0, [], trial)
        callback.on_experiment_end([])
        client = make_client(uri)
        (run,) = [r for r in client.search_runs([experiment_id(client, "ui-sweep")])
                  if schema.TRIAL_KEY in r.data.tags]
        assert (run.info.start_time, run.info.end_time) == (
            1_000_000, 4_000_000 if resumed else 2_000_000)


def chromium_dom(url, profile):
    """The page's DOM once Chromium has rendered the single-page app (a fresh profile, so no
    remembered "Model training" toggle), in a window wide enough for the view's columns."""
    chromium = shutil.which("chromium")
    if chromium is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is needed (.ci/run installs it)")
        pytest.skip("headless Chromium not installed (apt-get install chromium)")
    for budget in (15000, 40000):  # a second try if the app had not rendered either page
        command = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                   "--disable-background-networking", "--disable-component-update",
                   "--disable-sync", f"--user-data-dir={profile}-{budget}",
                   "--window-size=1400,900",
                   f"--virtual-time-budget={budget}", "--dump-dom", url]
        dom = subprocess.run(command, capture_output=True, text=True, timeout=180,
                             check=True).stdout
        if 'role="grid"' in dom or GENAI_PAGE in dom:
            break
    return dom


def test_the_link_opens_the_runs_table_in_headless_chromium(mlflow_server, tmp_path):  # noqa: F811
    plan, experiment, runs = log_sweep(mlflow_server.uri, tmp_path)
    eid = experiment.experiment_id
    (link,) = re.findall(r"^  open (\S+)$", ui_lines(mlflow_server.uri, [plan.experiment]),
                         re.MULTILINE)  # what the sweep prints
    assert link == f"{mlflow_server.uri}/#/experiments/{eid}/{RUNS_QUERY}"
    started = time.perf_counter()
    dom = chromium_dom(link, tmp_path / "profile-link")
    print(f"\n[timing] the link in chromium: {time.perf_counter() - started:.1f} s")
    assert GENAI_PAGE not in dom
    # the runs table (an AG Grid with a Run Name column) lists every run, trials included
    assert 'role="grid"' in dom and 'data-testid="sort-header-Run Name"' in dom
    assert len(runs) == 3
    for run in runs:
        assert f'href="#/experiments/{eid}/runs/{run.info.run_id}"' in dom, run.info.run_name
        assert f">{run.info.run_name}<" in dom
    # the saved view: the name column wide enough for a trial's name, then task, algo, seed
    # and the final score, each trial's in its cell (the parent run has none)
    for column in ("task", "algo", "seed", "eval/score"):
        assert f'data-testid="sort-header-{column}"' in dom, column
    assert re.search(r'col-id="attributes.`Run Name`"[^>]*width: 360px', dom)
    cells = re.findall(r'id="cell-((?:tags|metrics)\.`[^`]+`)-\d+"[^>]*>([^<]*)</span>', dom)
    assert {("tags.`task`", "button-press"), ("tags.`algo`", "bc"), ("tags.`algo`", "preforl"),
            ("tags.`seed`", "0")} <= set(cells), cells
    assert cells.count(("metrics.`eval/score`", "50")) == 2, cells  # each trial's

    # without the link's parameters the same experiment opens on the GenAI page (MLflow 3.18)
    dom = chromium_dom(f"{mlflow_server.uri}/#/experiments/{eid}", tmp_path / "profile-plain")
    assert GENAI_PAGE in dom and 'role="grid"' not in dom, (
        "MLflow's plain experiment address no longer opens the GenAI page: check what it "
        "shows now, and whether GENAI_PAGE still names that page")
