"""The claims' verdict rule on score sets with known answers, and the report's Claims section."""

import csv
import math

import numpy as np
import pytest
from scipy.stats import t as student_t

from tests.test_report import Store
from tracking.claims import build_claims, load_claims
from tracking.profiles import iqm_curve, performance_profile
from tracking.report import build_report
from tracking.results import RunResult
from tracking.verdicts import (
    bootstrap_effect,
    equivalence,
    seeds_needed,
    superiority,
    welch_difference,
)


def exactly(mean: float, std: float, n: int) -> np.ndarray:
    """n scores with exactly this mean and sample standard deviation (ddof 1)."""
    z = np.linspace(-1.0, 1.0, n)
    return mean + std * (z - z.mean()) / z.std(ddof=1)


def test_clearly_better_is_reproduced_and_clearly_worse_is_not():
    better, worse = exactly(80, 2, 5), exactly(50, 2, 5)
    effect = welch_difference(better, worse)
    assert effect.point == pytest.approx(30) and 25 < effect.low < effect.high < 35
    assert superiority(effect).outcome == "reproduced"
    assert superiority(welch_difference(worse, better)).outcome == "not reproduced"
    # a claimed minimum effect above what the interval allows: excluded, not reproduced
    assert superiority(effect, threshold=40).outcome == "not reproduced"


def test_welch_interval_by_hand():
    a, b = exactly(10, 3, 4), exactly(6, 1, 6)
    se = math.sqrt(9 / 4 + 1 / 6)
    df = se**4 / ((9 / 4) ** 2 / 3 + (1 / 6) ** 2 / 5)
    effect = welch_difference(a, b)
    assert effect.point == pytest.approx(4)
    assert effect.high - effect.point == pytest.approx(student_t.ppf(0.975, df) * se)


def test_equal_within_the_margin_is_equivalent_and_far_apart_is_not():
    default, other = exactly(100, 1, 5), exactly(100.5, 1, 5)
    assert equivalence(welch_difference(other, default), margin=5).outcome == "reproduced"
    far = exactly(112, 1, 5)
    assert equivalence(welch_difference(far, default), margin=5).outcome == "not reproduced"
    assert equivalence(welch_difference(default, far), margin=5).outcome == "not reproduced"


def test_wide_spread_is_inconclusive_with_the_seeds_that_would_decide_it():
    # means 20 and 10, both sample variances 200, 2 seeds each: d = 10, interval 10 ± 60.8
    effect = welch_difference([10.0, 30.0], [0.0, 20.0])
    verdict = superiority(effect)
    assert verdict.outcome == "inconclusive"
    # by hand: the smallest n with t(0.975, 2n - 2) * sqrt((200 + 200) / n) < 10
    width = [student_t.ppf(0.975, 2 * n - 2) * math.sqrt(400 / n) for n in (16, 17)]
    assert width[0] >= 10 > width[1]
    assert (verdict.seeds_needed, verdict.more_seeds) == (17, 15)
    assert "about 15 more seeds per setting would decide it (17 in all)" in verdict.why
    # and 17 seeds at that spread do decide it
    decided = welch_difference(exactly(20, math.sqrt(200), 17), exactly(10, math.sqrt(200), 17))
    assert superiority(decided).outcome == "reproduced"
    assert superiority(welch_difference(exactly(20, math.sqrt(200), 16),
                                        exactly(10, math.sqrt(200), 16))).outcome == "inconclusive"


def test_equivalence_seeds_needed_measure_to_the_margin():
    # effect 1, margin 5: the interval must shrink below the distance 4 to the margin
    a, b = exactly(101, 4, 3), exactly(100, 4, 3)
    verdict = equivalence(welch_difference(a, b), margin=5)
    assert verdict.outcome == "inconclusive"
    n = verdict.seeds_needed
    assert n is not None and n > 3
    for seeds, inside in ((n - 1, False), (n, True)):
        effect = welch_difference(exactly(101, 4, seeds), exactly(100, 4, seeds))
        assert (equivalence(effect, margin=5).outcome == "reproduced") is inside


def test_too_few_seeds_is_inconclusive():
    one = welch_difference([90.0], [10.0, 12.0])  # a single seed: no spread, no interval
    verdict = superiority(one)
    assert verdict.outcome == "inconclusive" and verdict.seeds_needed is None
    assert "too few seeds: 1 per setting" in verdict.why
    # an aggregate needs 3 seeds a task: a clear 2-seed interval still decides nothing
    effect = bootstrap_effect(30.0, 25.0, 35.0, seeds=2)
    verdict = superiority(effect)
    assert verdict.outcome == "inconclusive" and verdict.seeds_needed == 3
    assert verdict.why.startswith("too few seeds; about 1 more seed per setting")


def test_bootstrap_seeds_needed_by_hand_and_the_boundary():
    # half-width 4 at 4 seeds; it must fall below |2 - 0| = 2: 4 sqrt(4 / n) < 2, n > 16
    effect = bootstrap_effect(2.0, -2.0, 6.0, seeds=4)
    assert seeds_needed(effect, 2.0) == 17
    assert superiority(effect).seeds_needed == 17
    on_the_line = welch_difference([1.0, 3.0], [1.0, 3.0])
    verdict = superiority(on_the_line)
    assert verdict.outcome == "inconclusive" and verdict.seeds_needed is None
    assert "sits on the boundary" in verdict.why
    # probability of improvement: threshold 0.5
    assert superiority(bootstrap_effect(0.9, 0.7, 1.0, seeds=5), 0.5).outcome == "reproduced"
    assert superiority(bootstrap_effect(0.3, 0.1, 0.5, seeds=5), 0.5).outcome == "not reproduced"


def test_claims_data_covers_the_brief():
    claims = {c.id: c for c in load_claims()}
    assert {"bc-metaworld", "sigma-large", "ratio", "lambda", "k", "cpl-maze2d"} <= set(claims)
    assert claims["bc-metaworld"].where.startswith("Table 4")
    assert claims["bc-metaworld"].paper_obs == "image"
    for name in ("ratio", "lambda", "k"):
        assert claims[name].kind == "equivalence" and claims[name].margin == 5
    assert claims["lambda"].b == ("0.5",) and claims["k"].b == ("100",)
    assert claims["ratio"].b == ("inf",)


def run(task, algo, seed, score, *, suite="metaworld", ablation="none", profile="quick", **params):
    base = {"obs": "state", "eval_episodes": "50", "policy": "fixed_var", "seed": str(seed),
            "algo": algo, **{k: str(v) for k, v in params.items()}}
    return RunResult(f"{suite}-{task}-{algo}-{ablation}-{params}-{seed}", suite, task, algo,
                     ablation, seed, base, {}, score, ((10, score / 2), (20, score)), profile)


def test_runs_in_different_settings_are_never_pooled():
    runs = [run("hammer", "preforl", s, 90.0 + s) for s in range(3)]
    runs += [run("hammer", "bc", s, 50.0 + s) for s in range(3)]
    runs += [run("hammer", "bc", s, 95.0 + s, policy="gaussian") for s in range(3)]
    (claim,) = [c for c in load_claims() if c.id == "bc-metaworld"]
    claims = build_claims(runs, [claim], reps=200)
    (contrast,) = claims.contrasts  # the Gaussian BC has no PREFORL in its setting
    assert [r.score for r in contrast.b["hammer"]] == [50.0, 51.0, 52.0]
    assert {row.outcome for row in claims.rows} == {"reproduced"}
    assert "policy=fixed_var" in claims.rows[0].setting  # what tells it from the other setting
    # a variant of the claim's suite is its own setting, flagged; the paper's effect still shown
    runs += [run("hammer", algo, s, score + s, suite="metaworld-full-demos")
             for s in range(3) for algo, score in (("preforl", 60.0), ("bc", 70.0))]
    claims = build_claims(runs, [claim], reps=200)
    assert [c.setting.suite for c in claims.contrasts] == ["metaworld", "metaworld-full-demos"]
    (full,) = [r for r in claims.rows if r.setting.startswith("metaworld-full-demos")]
    assert full.outcome == "not reproduced" and full.paper_effect == pytest.approx(5.4)
    assert full.differs[0] == "suite metaworld-full-demos (paper: metaworld)"


def test_a_compound_claim_compares_a_pair_that_differs_in_two_params():
    """bc-metaworld-gaussian: PREFORL in its default form against BC as a learned-variance
    Gaussian, runs whose settings differ in algo and policy; BC's default form is left out."""
    runs = [run("hammer", "preforl", s, 90.0 + s) for s in range(3)]
    runs += [run("hammer", "bc", s, 95.0 + s) for s in range(3)]
    runs += [run("hammer", "bc", s, 50.0 + s, policy="gaussian") for s in range(3)]
    runs += [run("hammer", "preforl", s, 10.0, policy="gaussian") for s in range(3)]
    (claim,) = [c for c in load_claims() if c.id == "bc-metaworld-gaussian"]
    assert claim.names == ("algo", "policy") and claim.parts("bc+gaussian") == {
        "algo": "bc", "policy": "gaussian"}
    claims = build_claims(runs, [claim], reps=200)
    (contrast,) = claims.contrasts
    assert [r.score for r in contrast.a["hammer"]] == [90.0, 91.0, 92.0]
    assert [r.score for r in contrast.b["hammer"]] == [50.0, 51.0, 52.0]
    (row,) = claims.rows
    assert row.comparison == "PREFORL (policy=fixed_var) vs BC (policy=gaussian)"
    assert row.outcome == "reproduced" and row.effect.point == pytest.approx(40.0)
    assert row.paper_effect == pytest.approx(98.7 - 93.3)  # the paper's own PREFORL - BC
    assert "no runs of both" in build_claims(runs[:6], [claim], reps=200).rows[0].setting


def test_runs_that_all_score_the_same_make_a_vacuous_verdict():
    """door-open at 100 for every ratio and seed: equivalence holds and says nothing."""
    (claim,) = [c for c in load_claims() if c.id == "ratio"]
    runs = [run(task, "preforl", s, 100.0, ablation="ratio", ratio=r)
            for task in ("door-open", "button-press") for s in range(3)
            for r in ("1", "inf")]
    runs += [run("soccer", "preforl", s, 60.0 + s + (r == "1"), ablation="ratio", ratio=r)
             for s in range(3) for r in ("1", "inf")]
    rows = build_claims(runs, [claim], reps=200).rows
    by_scope = {row.scope: row for row in rows}
    assert by_scope["door-open"].outcome == "reproduced"
    assert by_scope["door-open"].vacuous == ("vacuous: every run of both sides scored 100, so "
                                             "these runs cannot tell ratio=1 from ratio=∞")
    assert by_scope["soccer"].vacuous == "" and by_scope["3 tasks"].vacuous == ""
    from tracking.claims_render import verdict_text

    assert verdict_text(by_scope["door-open"]).startswith("reproduced (vacuous: every run")


def test_performance_profile_and_iqm_curve_by_hand():
    scores = {"a": [1.0, 2.0, 3.0, 4.0], "b": [10.0, 20.0]}
    fraction, low, high = performance_profile(scores, [0.0, 2.5, 15.0, 25.0], reps=200)
    # mean over tasks of the fraction above τ: (1 + 1) / 2, (0.5 + 1) / 2, (0 + 0.5) / 2, 0
    assert fraction.tolist() == [1.0, 0.75, 0.25, 0.0]
    assert np.all(low <= fraction) and np.all(fraction <= high)
    assert low[0] == high[0] == 1.0 and low[-1] == high[-1] == 0.0
    steps, point, c_low, c_high = iqm_curve(
        {"a": [((10, 1.0), (20, 5.0)), ((10, 3.0),)]}, reps=200)
    assert steps.tolist() == [10, 20] and point.tolist() == [2.0, 5.0]
    assert c_low[1] == c_high[1] == 5.0  # one run at step 20


@pytest.fixture
def claims_store(tmp_path):
    s = Store(tmp_path)
    for task in ("hammer", "soccer"):
        for seed in range(3):
            s.add("metaworld", task, "preforl", seed, [60.0, 90.0 + 2 * seed], profile="quick",
                  obs="state", eval_episodes=50)
            s.add("metaworld", task, "bc", seed, [40.0, 50.0 + 2 * seed], profile="quick",
                  obs="state", eval_episodes=50)
    for lam, scores in ((0.5, [80.0, 81.0, 82.0]), (0.25, [80.5, 81.0, 81.5]),
                        (1.0, [40.0, 41.0, 42.0])):
        for seed, score in enumerate(scores):
            s.add("metaworld", "door-open", "preforl", seed, [score], ablation="lambda",
                  swept="lam", profile="quick", obs="state", eval_episodes=50, lam=lam)
    return s


def test_report_claims_section(claims_store, tmp_path):
    report = build_report(claims_store.uri, [claims_store.experiment], tmp_path / "out",
                          log_to_mlflow=False)
    rows = list(csv.DictReader(open(tmp_path / "out" / "claims.csv")))
    by = {(r["claim"], r["comparison"], r["scope"], r["statistic"]): r for r in rows}
    bc = by[("bc-metaworld", "PREFORL vs BC", "2 tasks", "IQM difference")]
    assert bc["verdict"] == "reproduced" and float(bc["effect"]) == pytest.approx(40.0)
    assert by[("bc-metaworld", "PREFORL vs BC", "2 tasks", "P(A > B)")]["verdict"] == "reproduced"
    hammer = by[("bc-metaworld", "PREFORL vs BC", "hammer", "difference of means")]
    assert hammer["verdict"] == "reproduced"
    assert float(hammer["paper_effect"]) == pytest.approx(98.7 - 93.3)
    assert by[("lambda", "λ=0.25 vs λ=0.5", "door-open", "difference of means")]["verdict"] \
        == "reproduced"
    assert by[("lambda", "λ=1 vs λ=0.5", "door-open", "difference of means")]["verdict"] \
        == "not reproduced"
    # one task: its own row is the verdict, no aggregate over a single task
    assert not [r for r in rows if r["claim"] == "lambda" and r["statistic"] != "difference of means"]
    # claims without runs keep their row
    assert by[("sigma-large", "σ ∈ {1%, 2%} vs σ ∈ {5%, 8%}", "—", "")]["verdict"] == "no runs"
    assert by[("cpl-metaworld", "PREFORL vs CPL", "—", "")]["verdict"] == "no runs"
    assert {r["claim"] for r in rows} == {c.id for c in load_claims()}

    setting = ("metaworld, obs=state, profile=quick, seeds 3/3 per task, 50 episodes; not the "
               "paper's setting: obs state (paper: image); profile quick (paper: paper)")
    markdown = report.markdown.read_text()
    assert "## Claims: the paper's claims and our verdicts" in markdown
    assert (f"| bc-metaworld | Table 4; Section 4 (MetaWorld) | PREFORL vs BC | 2 tasks | "
            f"IQM difference | {setting} | > 0 | 40.0 [") in markdown
    assert "suite metaworld (paper: adroit)" in markdown  # λ was the paper's Adroit ablation
    assert "*inconclusive* otherwise" in markdown  # the rule, stated
    assert "![Claim bc-metaworld: PREFORL vs BC" in markdown
    page = report.html.read_text()
    assert '<table class="claims">' in page and setting in page.replace("&#x27;", "'")
    assert {path.name for _, path in report.figures} >= {"claim_bc-metaworld.png",
                                                         "claim_lambda.png"}
    # the tables hold the rows with runs; the claims no run bears on get one line, not rows
    assert "| no runs |" not in markdown and "no runs</td>" not in page
    idle = next(line for line in markdown.splitlines() if line.startswith("No run of these"))
    assert "sigma-large (Figure 4 (left))" in idle and "cpl-metaworld (Table 8)" in idle
    named = idle.replace("(", " ").replace(",", " ").split()
    assert "bc-metaworld" not in named and "lambda" not in named
    assert "- **sigma-large**" not in markdown and "- **bc-metaworld**" in markdown
