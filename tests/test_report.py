"""``python -m tracking.report`` on an MLflow store filled with known values."""

import csv
import importlib.util
import math
import os
import re
import shutil

import numpy as np
import pytest
from matplotlib.image import imread

from tracking.mlflow_logger import experiment_id, find_or_create_run, make_client
from tracking.render import inline_html
from tracking.report import build_report, main
from tracking.results import load_runs


class Store:
    """A sqlite store with one sweep (a parent run) whose child runs have chosen scores."""

    def __init__(self, tmp_path, experiment="sweep"):
        self.uri = f"sqlite:///{tmp_path}/mlflow.db"
        self.experiment = experiment
        self.client = make_client(self.uri)
        self.experiment_id = experiment_id(self.client, experiment)
        self.parent = find_or_create_run(self.client, self.experiment_id, key_tag="sweep",
                                         key=experiment, run_name=experiment, tags={})

    def add(self, suite, task, algo, seed, scores, *, ablation="none", status="FINISHED", swept="",
            profile=None, **params):
        """``scores``: the eval/score at steps 10, 20, ... (the last one is the run's score)."""
        values = "-".join(f"{k}={v}" for k, v in params.items())
        key = f"{suite}-{task}-{algo}-{ablation}-{values}-seed{seed}"
        tags = {"suite": suite, "task": task, "algo": algo, "ablation": ablation, "seed": seed,
                "swept": swept, **({"profile": profile} if profile else {})}
        run = find_or_create_run(
            self.client, self.experiment_id, key_tag="trial_key", key=key, run_name=key,
            parent_run_id=self.parent.run_id, tags=tags)
        run.log_params({"seed": seed, **params})
        for i, score in enumerate(scores):
            run.log_metrics({"eval/score": score}, step=10 * (i + 1))
        run.finish(status)
        return run


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path)
    for seed, final in enumerate([100.0, 110.0, 120.0]):
        s.add("adroit", "pen-human", "preforl", seed, [final / 2, final])
    for seed, final in enumerate([50.0, 60.0]):
        s.add("adroit", "pen-human", "bc", seed, [final])
    s.add("adroit", "door-human", "preforl", 0, [15.0])
    s.add("adroit", "door-human", "bc", 0, [15.0])
    s.add("adroit", "pen-cloned", "preforl", 0, [90.0], status="FAILED")
    s.add("adroit", "pen-cloned", "bc", 0, [90.0], status="RUNNING")
    for seed, final in enumerate([1.0, 3.0]):
        s.add("adroit", "pen-human", "preforl", seed, [final], ablation="lambda", lam=0.25)
    s.add("adroit", "pen-human", "preforl", 0, [5.0], ablation="lambda", lam=0.5)
    for seed, final in enumerate([80.0, 90.0]):
        s.add("metaworld", "door-open", "preforl", seed, [final], ablation="sigma", sigma=0.01)
    s.add("metaworld", "door-open", "preforl", 0, [70.0], ablation="sigma", sigma=0.02)
    return s


def read_csv(path):
    with open(path, newline="") as file:
        return {(row["task"], row["column"], row["source"]): row for row in csv.DictReader(file)}


def test_cells_bold_seed_counts_and_missing(store, tmp_path):
    report = build_report(store.uri, [store.experiment], tmp_path / "out")
    assert [t.spec.number for t in report.tables] == [1, 6]
    cells = read_csv(tmp_path / "out" / "table1_adroit.csv")
    pen = cells[("pen-human", "PREFORL", "ours")]
    assert float(pen["mean"]) == 110.0 and math.isclose(float(pen["std"]), math.sqrt(200 / 3))
    assert (pen["seeds"], pen["bold"]) == ("3", "1")
    bc = cells[("pen-human", "BC", "ours")]
    assert (float(bc["mean"]), float(bc["std"]), bc["seeds"], bc["bold"]) == (55.0, 5.0, "2", "0")
    assert cells[("pen-human", "CPL", "ours")]["seeds"] == "0"  # no CPL runs: missing
    assert cells[("pen-human", "CPL", "ours")]["mean"] == ""
    assert cells[("pen-cloned", "PREFORL", "ours")]["mean"] == ""  # failed / running: left out
    assert cells[("pen-cloned", "BC", "ours")]["mean"] == ""
    # a tie in our cells: both bold; the paper's best of the row is bold among the paper's
    assert cells[("door-human", "PREFORL", "ours")]["bold"] == "1"
    assert cells[("door-human", "BC", "ours")]["bold"] == "1"
    paper = cells[("pen-human", "PREFORL", "paper")]
    assert (float(paper["mean"]), float(paper["std"]), paper["bold"]) == (119.0, 3.1, "1")
    assert cells[("pen-human", "ReBRAC", "paper")]["bold"] == "0"
    assert cells[("pen-human", "CQL", "paper")]["std"] == ""  # published without a std
    # every paper row of Table 1 is there, ours missing where no run exists
    tasks = {task for task, _, _ in cells}
    assert len(tasks) == 12 and cells[("relocate-expert", "PREFORL", "ours")]["seeds"] == "0"

    markdown = report.markdown.read_text()
    assert ("| pen-human | **110.0 ± 8.2** (3) | **119.0 ± 3.1** | 55.0 ± 5.0 (2) | 34.4 | — | "
            "100.1 ± 2.2 | 37.5 | 81.5 ± 17.5 | 81.8 ± 14.9 | 72.1 | 103.5 ± 14.1 |") in markdown
    assert "| Task | PREFORL (ours) | PREFORL (paper) | BC (ours) | BC (paper) | CPL (ours) |" in markdown
    assert "left out: 1 failed, 1 running" in markdown
    # what a score is, for each suite the report shows
    assert ("Scores are each run's last `eval/score`; adroit: D4RL normalized score, "
            "100*(mean return - ref_min)/(ref_max - ref_min); metaworld: success % (success at "
            "any step).") in markdown
    assert "Tables with no runs yet: 2, 3, 4, 5, 7, 8, 9." in markdown


def test_ablation_table_columns_are_the_swept_values(store, tmp_path):
    build_report(store.uri, [store.experiment], tmp_path / "out", log_to_mlflow=False)
    cells = read_csv(tmp_path / "out" / "table6_adroit_lambda.csv")
    assert {(c, s) for _, c, s in cells} == {
        ("λ=0.25", "ours"), ("λ=0.25", "paper"), ("λ=0.5", "ours"), ("λ=0.5", "paper"),
        ("λ=1", "paper")}
    low = cells[("pen-human", "λ=0.25", "ours")]
    assert (float(low["mean"]), float(low["std"]), low["seeds"], low["bold"]) == (2.0, 1.0, "2", "0")
    assert cells[("pen-human", "λ=0.5", "ours")]["bold"] == "1"
    assert float(cells[("hammer-expert", "λ=1", "paper")]["mean"]) == 122.5
    assert cells[("hammer-expert", "λ=0.5", "ours")]["mean"] == ""


def test_the_papers_grids_run_on_metaworld_and_full_demos_have_their_own_tables(tmp_path):
    """Tables 5-7 on MetaWorld (the paper ran them on Adroit): our columns alone, no Adroit
    rows; Table 4 on full-length demonstrations: beside the paper's Table 4 columns."""
    s = Store(tmp_path)
    for ratio, finals in (("1", [40.0, 50.0]), ("inf", [60.0])):
        for seed, final in enumerate(finals):
            s.add("metaworld", "soccer", "preforl", seed, [final], ablation="ratio", ratio=ratio)
    s.add("metaworld-full-demos", "soccer", "preforl", 0, [26.0])
    s.add("metaworld-full-demos", "soccer", "bc", 0, [32.0])
    report = build_report(s.uri, [s.experiment], tmp_path / "out", log_to_mlflow=False)
    assert [(t.spec.number, t.spec.suite) for t in report.tables] == [
        (4, "metaworld-full-demos"), (5, "metaworld")]
    ratio = read_csv(tmp_path / "out" / "table5_metaworld_ratio.csv")
    assert set(ratio) == {("soccer", "ratio=1", "ours"), ("soccer", "ratio=∞", "ours")}
    assert float(ratio[("soccer", "ratio=1", "ours")]["mean"]) == 45.0
    full = read_csv(tmp_path / "out" / "table4_metaworld-full-demos.csv")
    assert float(full[("soccer", "BC", "ours")]["mean"]) == 32.0
    assert float(full[("soccer", "PREFORL", "paper")]["mean"]) == 67.7  # the paper's Table 4
    markdown = report.markdown.read_text()
    assert "## Table 5: Degraded-to-preferred ratio (MetaWorld, PREFORL)" in markdown
    assert "The paper ran this grid on Adroit" in markdown
    assert [(c.suite, c.baseline) for c in report.comparisons] == [("metaworld-full-demos", "BC")]


def test_runs_with_different_swept_values_are_separate_columns(tmp_path):
    s = Store(tmp_path)
    for sigma, finals in ((0.01, [60.0, 80.0]), (0.05, [20.0])):
        for seed, final in enumerate(finals):
            s.add("metaworld", "hammer", "preforl", seed, [final], swept="sigma", sigma=sigma)
    s.add("metaworld", "hammer", "bc", 0, [50.0])
    report = build_report(s.uri, [s.experiment], tmp_path / "out", log_to_mlflow=False)
    markdown = report.markdown.read_text()
    assert ("| Task | PREFORL [sigma=0.01] (ours) | PREFORL [sigma=0.05] (ours) | PREFORL (paper) "
            "| BC (ours) | BC (paper) |") in markdown
    assert "| hammer | **70.0 ± 10.0** (2) | 20.0 ± 0.0 (1) | **98.7 ± 0.9** | 50.0 ± 0.0 (1) |" in markdown
    assert [(c.setting, c.baseline, c.improvement[0]) for c in report.comparisons] == [
        ("sigma=0.01", "BC", 1.0), ("sigma=0.05", "BC", 0.0)]


def test_a_fixed_hyperparameter_that_differs_between_sweeps_is_a_separate_setting(tmp_path):
    """BC fixed to policy=gaussian by one sweep (--set) beside the main table's BC: its own
    column, and PREFORL is compared with the BC of its own setting, not a pool of both."""
    s = Store(tmp_path)
    for seed in range(2):
        s.add("metaworld", "hammer", "preforl", seed, [80.0], policy="fixed_var", k=100)
        s.add("metaworld", "hammer", "bc", seed, [70.0], policy="fixed_var", k=100)
        s.add("metaworld", "hammer", "bc", seed, [90.0], policy="gaussian", k=100)
    report = build_report(s.uri, [s.experiment], tmp_path / "out", log_to_mlflow=False)
    markdown = report.markdown.read_text()
    assert ("| PREFORL [policy=fixed_var] (ours) | PREFORL (paper) | BC [policy=fixed_var] (ours) "
            "| BC [policy=gaussian] (ours) | BC (paper) |") in markdown
    assert "| 70.0 ± 0.0 (2) | **90.0 ± 0.0** (2) |" in markdown  # never 80.0 ± 11.5 (4)
    assert [(c.setting, c.baseline, c.baseline_runs, c.improvement[0])
            for c in report.comparisons] == [("policy=fixed_var", "BC", 2, 1.0)]
    # alone in its report, a BC that is not its profile's form still says which it is
    alone = Store(tmp_path / "alone")
    alone.add("metaworld", "hammer", "bc", 0, [90.0], profile="quick", policy="gaussian",
              k=100)
    alone.add("metaworld", "hammer", "bc", 1, [70.0], profile="quick", k=100)  # k: profile's
    markdown = build_report(alone.uri, [alone.experiment], tmp_path / "alone-out",
                            log_to_mlflow=False).markdown.read_text()
    assert "| BC [policy=gaussian] (ours) |" in markdown and "[k=" not in markdown


def test_comparisons_hand_computed(store, tmp_path):
    report = build_report(store.uri, [store.experiment], tmp_path / "out", log_to_mlflow=False)
    (comparison,) = report.comparisons
    assert (comparison.table, comparison.baseline) == (1, "BC")
    assert comparison.tasks == ("pen-human", "door-human")
    # pen-human: PREFORL wins all 3x2 pairs; door-human: one tie -> (1 + 0.5) / 2
    assert comparison.improvement[0] == 0.75
    # IQM of [15, 100, 110, 120]: one cut from each end; of [15, 50, 60]: nothing cut
    assert comparison.preforl_iqm[0] == 105.0
    assert math.isclose(comparison.baseline_iqm[0], 125 / 3)
    low, high = comparison.preforl_iqm[1:]
    assert low <= 105.0 <= high
    again = build_report(store.uri, [store.experiment], tmp_path / "again", log_to_mlflow=False)
    assert again.comparisons == report.comparisons  # seeded bootstrap
    rows = list(csv.DictReader(open(tmp_path / "out" / "comparisons.csv")))
    assert rows[0]["baseline"] == "BC" and float(rows[0]["p_improvement"]) == 0.75


def test_figures_are_written_and_not_blank(store, tmp_path):
    report = build_report(store.uri, [store.experiment], tmp_path / "out", log_to_mlflow=False)
    names = sorted(path.name for _, path in report.figures)
    # metaworld has σ runs only; the claims bc-adroit and lambda each have a compared pair
    assert names == ["claim_bc-adroit.png", "claim_lambda.png", "figure3_adroit.png",
                     "figure4_sigma.png"]
    for _, path in report.figures:
        pixels = imread(path)
        assert pixels.shape[0] > 200 and pixels.shape[1] > 200
        assert np.std(pixels[..., :3]) > 0.05  # lines and text, not a blank canvas


def test_html_is_one_file_with_inline_images(store, tmp_path):
    report = build_report(store.uri, [store.experiment], tmp_path / "out", log_to_mlflow=False)
    page = report.html.read_text()
    sources = re.findall(r'src="([^"]*)"', page)
    assert len(sources) == len(report.figures) + 1 == 5  # the figures and the forest plot
    assert all(src.startswith("data:image/png;base64,") for src in sources)
    assert not re.search(r"<link|<script|url\(|https?://", page)
    assert page.count("<table>") == 3  # Tables 1 and 6 and the comparisons
    assert page.count('<table class="claims">') == 1


def test_html_shows_the_markdowns_inline_code_as_code(store, tmp_path):
    report = build_report(store.uri, [store.experiment], tmp_path / "out", log_to_mlflow=False)
    assert "each run's last `eval/score`; adroit" in report.markdown.read_text()
    page = report.html.read_text()
    assert "each run&#x27;s last <code>eval/score</code>; adroit" in page
    text = re.sub(r"<style>.*?</style>|<img[^>]*>", "", page, flags=re.S)
    assert "`" not in text  # no markdown backticks left in the page
    # escaped inside and outside the code span; an unpaired backtick stays text
    assert inline_html("a `<b>&` c ` d") == "a <code>&lt;b&gt;&amp;</code> c ` d"


def test_report_is_logged_to_the_parent_run(store, tmp_path):
    build_report(store.uri, [store.experiment], tmp_path / "out")
    logged = {a.path for a in store.client.list_artifacts(store.parent.run_id, "report")}
    assert {"report/report.md", "report/report.html", "report/table1_adroit.csv",
            "report/table6_adroit_lambda.csv", "report/comparisons.csv",
            "report/figure3_adroit.png", "report/figure4_sigma.png", "report/claims.csv",
            "report/claim_bc-adroit.png"} <= logged


def test_resumed_step_keeps_its_latest_value(tmp_path):
    s = Store(tmp_path)
    run = s.add("maze2d", "umaze", "preforl", 0, [1.0, 2.0])
    run.log_metrics({"eval/score": 2.5}, step=20)  # the resumed trial evaluates step 20 again
    (result,) = load_runs(s.client, [s.experiment]).results
    assert result.curve == ((10, 1.0), (20, 2.5)) and result.score == 2.5


def test_partial_sweep_gives_partial_tables(tmp_path):
    s = Store(tmp_path)
    s.add("maze2d", "umaze", "preforl", 0, [2.0])
    report = build_report(s.uri, [s.experiment], tmp_path / "out", log_to_mlflow=False)
    (table,) = report.tables
    assert table.spec.number == 3 and table.tasks == ("umaze", "medium", "large")
    markdown = report.markdown.read_text()
    assert "| umaze | 2.00 ± 0.00 (1) | **2.22** | — | 1.19 | — | 2.07 | 1.05 |" in markdown
    assert "| large | — | **0.63** | — | 0.34 | — | 0.34 | 0.55 |" in markdown


def test_no_runs_and_unknown_experiment_fail_clearly(tmp_path, capsys):
    s = Store(tmp_path)
    assert main(["--tracking-uri", s.uri, "--experiment", "sweep", "--out", str(tmp_path)]) == 2
    assert "hold no finished, evaluated trial run" in capsys.readouterr().err
    assert main(["--tracking-uri", s.uri, "--experiment", "nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no experiment 'nope'" in err and "sweep" in err
    assert not (tmp_path / "report.md").exists()


def test_missing_sqlite_store_fails_clearly_and_is_not_created(tmp_path, capsys):
    missing = tmp_path / "elsewhere" / "mlflow.db"
    assert main(["--tracking-uri", f"sqlite:///{missing}", "--experiment", "sweep",
                 "--out", str(tmp_path / "report")]) == 2
    err = capsys.readouterr().err
    assert f"no MLflow store at sqlite:///{missing}" in err and "--tracking-uri" in err
    assert not missing.exists() and not (tmp_path / "report").exists()


def test_cli_combines_experiments(store, tmp_path, capsys):
    other = Store(tmp_path, experiment="maze")
    other.add("maze2d", "umaze", "bc", 0, [1.5])
    assert main(["--tracking-uri", store.uri, "--experiment", "sweep", "--experiment", "maze",
                 "--out", str(tmp_path / "both"), "--no-log"]) == 0
    assert "(3 tables, 5 figures, 14 runs)" in capsys.readouterr().out
    assert not store.client.list_artifacts(store.parent.run_id)


CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--no-first-run"]


@pytest.fixture
def browser_page(tmp_path):
    """A page of Debian's headless Chromium (installed by .ci/run), with a fresh profile."""
    if not shutil.which(CHROMIUM) or importlib.util.find_spec("playwright") is None:
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} and playwright are needed (.ci/run installs them)")
        pytest.skip("headless Chromium or playwright not installed")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as driver:
        context = driver.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=CHROMIUM, headless=True,
            args=CHROMIUM_FLAGS, viewport={"width": 1400, "height": 1000})
        try:
            yield context.new_page()
        finally:
            context.close()


def test_html_renders_in_headless_chromium(store, tmp_path, browser_page):
    report = build_report(store.uri, [store.experiment], tmp_path / "out", log_to_mlflow=False)
    problems = []
    browser_page.on("console", lambda m: problems.append(m.text) if m.type in ("error", "warning") else None)
    browser_page.on("pageerror", lambda error: problems.append(str(error)))
    browser_page.on("requestfailed", lambda request: problems.append(request.url))
    browser_page.goto(report.html.as_uri(), wait_until="load")
    images = browser_page.evaluate(
        "Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.naturalHeight])")
    # the forest plot first (as tall as the rows it has), then the figures
    assert len(images) == 5 and all(ok and w > 200 and h > 100 for ok, w, h in images)
    assert all(h > 200 for _, _, h in images[1:])
    # it opens on its verdicts: the counts and the forest plot on the first screen
    assert browser_page.locator("h2").first.inner_text() == "Verdicts"
    forest = browser_page.locator("#dashboard img").bounding_box()
    assert forest is not None and forest["y"] < 1000 and forest["height"] > 100
    assert "inconclusive" in browser_page.locator("#dashboard .counts").inner_text()
    assert browser_page.locator("table").count() == 4  # Tables 1 and 6, comparisons, claims
    assert browser_page.locator("td b").count() >= 2  # bold cells render as bold
    shot = tmp_path / "screenshot.png"
    browser_page.screenshot(path=str(shot), full_page=True)
    pixels = imread(shot)[..., :3]
    assert pixels.shape[0] > 1000 and np.std(pixels) > 0.05  # tables and figures, not blank
    assert problems == []


def test_forest_labels_name_the_setting_that_tells_two_rows_apart():
    """Two rows of one claim, comparison and scope from different sweeps: each label names
    what its setting has that not every row shares; the shared part goes to the title once."""
    from types import SimpleNamespace

    from tracking.dashboard import row_labels

    def row(setting):
        return SimpleNamespace(claim=SimpleNamespace(id="bc-metaworld"), scope="soccer",
                               comparison="PREFORL vs BC", setting_without_seeds=setting)

    labels, shared = row_labels([
        row("metaworld, obs=state, profile=quick, 50 episodes"),
        row("metaworld, obs=state, profile=quick, policy=gaussian, 50 episodes")])
    assert labels == ["bc-metaworld: PREFORL vs BC, soccer",
                      "bc-metaworld: PREFORL vs BC, soccer [policy=gaussian]"]
    assert shared == "metaworld, obs=state, profile=quick, 50 episodes"
    labels, shared = row_labels([row("metaworld, profile=quick, k=1, window=1"),
                                 row("metaworld, profile=quick, hidden=256,256")])
    assert labels[0].endswith("[k=1, window=1]") and labels[1].endswith("[hidden=256,256]")
    assert shared == "metaworld, profile=quick"
    # values that differ are named; parts only some rows have, not when those already tell
    # the rows apart; a row alone in its claim, comparison and scope has no suffix
    labels, _ = row_labels([
        row("metaworld, obs=state, 50 episodes, operators=action, steps=15000"),
        row("metaworld, obs=state, 50 episodes, operators=action, steps=3000"),
        row("metaworld, obs=state, 50 episodes, operators=action+state, steps=3000"),
        row("metaworld-full-demos, obs=state, 50 episodes")])
    assert [label.partition("[")[2] for label in labels] == [
        "metaworld, operators=action, steps=15000]", "metaworld, operators=action, steps=3000]",
        "metaworld, operators=action+state, steps=3000]", "metaworld-full-demos]"]
    alone = SimpleNamespace(claim=SimpleNamespace(id="lambda"), scope="soccer",
                            comparison="λ=1 vs λ=0.5",
                            setting_without_seeds="metaworld, policy=gaussian")
    assert row_labels([alone, row("metaworld")])[0][0] == "lambda: λ=1 vs λ=0.5, soccer"


def test_a_run_logged_before_a_hyperparameter_existed_is_of_the_same_setting(tmp_path):
    """An older run lacks ``eval_env`` and ``success_return`` (they joined later, at their
    defaults); a newer run of the same sweep logs them at the profile's values: one setting,
    not two columns, and the params read back at those values."""
    from tracking.results import _profile_params

    s = Store(tmp_path)
    logged = _profile_params("metaworld", "quick", "state", "bc")
    older = {name: value for name, value in logged.items()
             if name not in ("eval_env", "success_return", "seed", "algo")}
    s.add("metaworld", "soccer", "bc", 0, [30.0], profile="quick", **older)
    s.add("metaworld", "soccer", "bc", 1, [40.0], profile="quick",
          **{**older, "eval_env": logged["eval_env"], "success_return": logged["success_return"]})
    runs = load_runs(s.client, ["sweep"]).results
    assert len(runs) == 2 and runs[0].swept == runs[1].swept
    assert {r.params["success_return"] for r in runs} == {logged["success_return"]}
    assert {r.params["eval_env"] for r in runs} == {logged["eval_env"]}
