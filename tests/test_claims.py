"""The claims' verdict rule on score sets with known answers, and the report's Claims section.
The statistics under it (paired intervals, power, Holm, coverage) are in tests/test_inference.py."""

import csv
import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import nct
from scipy.stats import t as student_t

from tests.test_report import Store
from tracking.inference.claims import load_claims
from tracking.inference.effects import welch_difference
from tracking.inference.profiles import iqm_curve, performance_profile
from tracking.inference.render import verdict_text
from tracking.inference.rows import build_claims
from tracking.inference.verdicts import equivalence, superiority
from tracking.report import build_report
from tracking.results import RunResult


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


def test_wide_spread_is_inconclusive_with_the_seeds_for_80_percent_power():
    # means 20 and 10, both sample variances 200, 2 seeds each: d = 10, interval 10 ± 60.8
    effect = welch_difference([10.0, 30.0], [0.0, 20.0])
    verdict = superiority(effect)
    assert verdict.outcome == "inconclusive"

    def power(n):  # by hand: Welch's df at equal variances is 2n - 2
        df, shift = 2 * n - 2, 10 / math.sqrt(400 / n)
        critical = student_t.ppf(0.975, df)
        return nct.sf(critical, df, shift) + nct.cdf(-critical, df, shift)

    n = verdict.seeds_needed
    assert power(n - 1) < 0.8 <= power(n)
    assert verdict.more_seeds == n - 2
    assert f"about {n - 2} more seeds per setting would decide it with 80% power ({n} in all)" \
        in verdict.why
    # twice the seeds the interval needs to clear 0 at the observed effect (about 50% power)
    assert 30 <= n <= 36


def test_equivalence_seeds_needed_measure_to_the_margin():
    # effect 1, margin 5: the distance to the margin is 4
    a, b = exactly(101, 4, 3), exactly(100, 4, 3)
    verdict = equivalence(welch_difference(a, b), margin=5)
    assert verdict.outcome == "inconclusive"
    n = verdict.seeds_needed
    assert n is not None and n > 3
    # at n seeds and the observed spread, data exactly at the observed effect is decided
    effect = welch_difference(exactly(101, 4, n), exactly(100, 4, n))
    assert equivalence(effect, margin=5).outcome == "reproduced"


def test_too_few_seeds_is_inconclusive():
    one = welch_difference([90.0], [10.0, 12.0])  # a single seed: no spread, no interval
    verdict = superiority(one)
    assert verdict.outcome == "inconclusive" and verdict.seeds_needed is None
    assert "too few seeds or tasks for an interval: 1 seed per setting" in verdict.why


def test_an_effect_on_the_boundary_has_no_seed_count():
    on_the_line = welch_difference([1.0, 3.0], [1.0, 3.0])
    verdict = superiority(on_the_line)
    assert verdict.outcome == "inconclusive" and verdict.seeds_needed is None
    assert "sits on the boundary" in verdict.why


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
    claims = build_claims(runs, [claim])
    (contrast,) = claims.contrasts  # the Gaussian BC has no PREFORL in its setting
    assert [r.score for r in contrast.b["hammer"]] == [50.0, 51.0, 52.0]
    assert {row.outcome for row in claims.rows} == {"reproduced"}
    assert "policy=fixed_var" in claims.rows[0].setting  # what tells it from the other setting
    # a variant of the claim's suite is its own setting, flagged; the paper's effect still shown
    runs += [run("hammer", algo, s, score + s, suite="metaworld-full-demos")
             for s in range(3) for algo, score in (("preforl", 60.0), ("bc", 70.0))]
    claims = build_claims(runs, [claim])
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
    claims = build_claims(runs, [claim])
    (contrast,) = claims.contrasts
    assert [r.score for r in contrast.a["hammer"]] == [90.0, 91.0, 92.0]
    assert [r.score for r in contrast.b["hammer"]] == [50.0, 51.0, 52.0]
    (row,) = claims.rows
    assert row.comparison == "PREFORL (policy=fixed_var) vs BC (policy=gaussian)"
    assert row.outcome == "reproduced" and row.effect.point == pytest.approx(40.0)
    assert row.paper_effect == pytest.approx(98.7 - 93.3)  # the paper's own PREFORL - BC
    assert "no runs of both" in build_claims(runs[:6], [claim]).rows[0].setting


def test_the_transition_batch_reading_compares_default_preforl_with_bc_at_k_1():
    runs = [run("soccer", "preforl", s, 60.0 + s, k=100, window=200) for s in range(3)]
    runs += [run("soccer", "bc", s, 40.0 + 2 * s, k=1, window=1) for s in range(3)]
    runs += [run("soccer", "bc", s, 70.0, k=100, window=200) for s in range(3)]  # not this one
    (claim,) = [c for c in load_claims() if c.id == "bc-metaworld-transitions"]
    (row,) = build_claims(runs, [claim]).rows
    assert row.comparison == "PREFORL (k=100, window=200) vs BC (k=1, window=1)"
    assert row.effect.point == pytest.approx(19.0) and row.outcome == "reproduced"
    assert row.paper_effect == pytest.approx(42.7)  # soccer: 67.7 - 25.0


def test_runs_at_the_ceiling_get_no_verdict_and_the_rest_are_judged():
    """door-open and button-press at 100 for every ratio and seed: equivalence there would say
    nothing, so those rows get no verdict; soccer and the aggregate are judged."""
    (claim,) = [c for c in load_claims() if c.id == "ratio"]
    runs = [run(task, "preforl", s, 100.0, ablation="ratio", ratio=r)
            for task in ("door-open", "button-press") for s in range(3)
            for r in ("1", "inf")]
    runs += [run("soccer", "preforl", s, 60.0 + s + (r == "1"), ablation="ratio", ratio=r)
             for s in range(3) for r in ("1", "inf")]
    rows = build_claims(runs, [claim]).rows
    by_scope = {row.scope: row for row in rows}
    door = by_scope["door-open"]
    assert door.outcome == "no verdict (ceiling)" and not door.verdict.has_verdict
    assert verdict_text(door) == ("no verdict (ceiling): every run of both sides within 2 "
                                  "points of the score's maximum 100")
    assert door.holm == ""  # not in Holm's family
    # soccer: every seed's difference is 1, so no paired spread: Welch's interval, said so
    soccer = by_scope["soccer"]
    assert soccer.method == "Welch t (unpaired: every seed's difference the same, no paired spread)"
    assert soccer.outcome == "reproduced" and soccer.effect.point == pytest.approx(1.0)
    # over the 3 tasks: the task-level differences 0, 0, 1 with a t interval over tasks
    aggregate = by_scope["3 tasks"]
    half = student_t.ppf(0.975, 2) * np.std([0, 0, 1], ddof=1) / math.sqrt(3)
    assert aggregate.effect.point == pytest.approx(1 / 3)
    assert aggregate.effect.high == pytest.approx(1 / 3 + half)
    assert aggregate.outcome == "reproduced" and aggregate.method.startswith("t over tasks")


def test_an_aggregate_leaves_out_the_tasks_at_a_bound():
    """Tasks at 100 on both sides add zeros that carry no information: the mean over tasks is
    taken over the others, and says how many it left out."""
    (claim,) = [c for c in load_claims() if c.id == "bc-metaworld"]
    runs = [run(task, algo, s, 100.0) for task in ("door-open", "button-press") for s in range(3)
            for algo in ("preforl", "bc")]
    runs += [run(task, algo, s, base + s * (2 if algo == "bc" else 1) + gain * (algo == "preforl"))
             for task, base, gain in (("soccer", 40.0, 10.0), ("sweep", 60.0, 4.0))
             for s in range(3) for algo in ("preforl", "bc")]
    (aggregate,) = [r for r in build_claims(runs, [claim]).rows if r.scope == "4 tasks"]
    # soccer: 10 - 1 (BC's seeds climb 1 more a seed) = 9; sweep: 4 - 1 = 3
    assert aggregate.effect.point == pytest.approx(6.0)
    assert aggregate.method.startswith("t over tasks (2 tasks, 1 df)")
    assert aggregate.method.endswith("2 at a ceiling or floor left out")


def test_near_bound_and_zero_spread_rows_get_no_verdict():
    (claim,) = [c for c in load_claims() if c.id == "bc-metaworld"]
    floor = [run("hammer", algo, s, score) for s in range(3)
             for algo, score in (("preforl", 2.0 * (s == 1)), ("bc", 0.0))]
    assert build_claims(floor, [claim]).rows[0].outcome == "no verdict (floor)"
    # all 90 against all 80: a zero-width interval would read as certain
    flat = [run("hammer", algo, s, score) for s in range(3)
            for algo, score in (("preforl", 90.0), ("bc", 80.0))]
    assert build_claims(flat, [claim]).rows[0].outcome == "no verdict (no spread)"
    # one point of spread on one side is enough to judge
    spread = [run("hammer", algo, s, score + (algo == "bc") * s)
              for s in range(3) for algo, score in (("preforl", 90.0), ("bc", 80.0))]
    assert build_claims(spread, [claim]).rows[0].outcome == "reproduced"


def test_a_paired_row_names_its_method_and_its_data():
    (claim,) = [c for c in load_claims() if c.id == "bc-metaworld"]
    luck = [0.0, 30.0, -25.0, 12.0]  # a seed's shared luck, much larger than the effect
    own = [0.0, 1.0, -1.0, 0.5]  # PREFORL's own noise
    runs = [run("hammer", algo, s, 50.0 + luck[s] + gain)
            for s in range(4) for algo, gain in (("preforl", 5.0 + own[s]), ("bc", 0.0))]
    (row,) = build_claims(runs, [claim]).rows
    assert row.method == "paired t (4 seeds, 3 df)" and row.outcome == "reproduced"
    assert row.data.startswith("one demonstration set shared by every seed")
    # the same scores from two sweeps: unpaired, said so, and the luck makes it inconclusive
    other = [dataclasses.replace(r, sweep="second") if r.algo == "bc" else r for r in runs]
    (row,) = build_claims(other, [claim]).rows
    assert row.method == "Welch t (unpaired: a seed's runs come from different sweeps)"
    assert row.outcome == "inconclusive"
    # a dataset per seed
    per_seed = [dataclasses.replace(r, params={**r.params, "dataset_id": f"d{r.seed}"})
                for r in runs]
    (row,) = build_claims(per_seed, [claim]).rows
    assert row.data == "a demonstration set per seed" and row.method.startswith("paired t")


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
    bc = by[("bc-metaworld", "PREFORL vs BC", "2 tasks", "mean difference over tasks")]
    assert bc["verdict"] == "reproduced" and float(bc["effect"]) == pytest.approx(40.0)
    assert bc["holm"] == "reproduced" and float(bc["p_value"]) < 0.05
    # every task the same difference: the tasks' own errors, not a zero-width t over tasks
    assert bc["method"].startswith("t over tasks' own errors (2 tasks")
    assert not [r for r in rows if r["statistic"] == "P(A > B)"]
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

    setting = ("metaworld, obs=state, profile=quick, seeds 3/3 per task, 50 episodes; one "
               "demonstration set shared by every seed (the spread is training and evaluation "
               "noise); 0-100: success rate (%); not the paper's setting: obs state (paper: "
               "image); profile quick (paper: paper)")
    markdown = report.markdown.read_text()
    assert "## Claims: the paper's claims and our verdicts" in markdown
    assert (f"| bc-metaworld | Table 4; Section 4 (MetaWorld) | PREFORL vs BC | 2 tasks | "
            f"mean difference over tasks | {bc['method']} | {setting} | > 0 | 40.0 [") in markdown
    # the rule's coverage, measured on these runs, printed beside it; tallies kept apart
    coverage = next(line for line in markdown.splitlines() if line.startswith("Measured coverage"))
    assert "per-task rows" in coverage and "over-task rows" in coverage
    tally = next(line for line in markdown.splitlines() if line.startswith("All "))
    assert "reproduced" in tally and "Under Holm's adjustment" in tally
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
