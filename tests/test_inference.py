"""The statistics under the verdicts, on known answers: paired against unpaired intervals,
seeds at 80% power (textbook values and Monte Carlo), Holm's adjustment, Maze2D's scale, and
the measured coverage of the rule (``tracking.inference.calibration``, ``tracking.calibrate``)."""

import json
import math

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.test_claims import run
from tracking.calibrate import main as calibrate
from tracking.inference.calibration import PairModel, coverage
from tracking.inference.claims import load_claims
from tracking.inference.effects import paired_difference, tasks_difference, welch_difference
from tracking.inference.multiplicity import holm
from tracking.inference.power import seeds_for_power
from tracking.inference.rows import build_claims
from tracking.inference.scales import scale_of
from tracking.inference.verdicts import superiority
from tracking.paper import table_cells
from tracking.tables import PAPER_NAMES

ARCHIVE = "results/cpu/runs/cpu-a-table4-metaworld-state.jsonl"


def standardized(n: int) -> np.ndarray:
    """n values with mean 0 and sample SD 1."""
    z = np.linspace(-1.0, 1.0, n)
    return (z - z.mean()) / z.std(ddof=1)


def test_paired_interval_is_much_narrower_under_a_shared_seed_effect_and_both_cover():
    """A seed's luck (SD 20) shared by both settings, their own noise SD 2, a true effect 3:
    the paired interval cancels the luck and covers at its nominal 95%; Welch's cannot, and
    stays valid only by being far wider (it over-covers)."""
    rng = np.random.default_rng(7)
    effect, seeds, reps = 6.0, 5, 4000
    luck = rng.normal(0, 20, (reps, seeds))
    a = 50 + effect + luck + rng.normal(0, 2, (reps, seeds))
    b = 50 + luck + rng.normal(0, 2, (reps, seeds))
    paired = [paired_difference(x - y) for x, y in zip(a, b, strict=True)]
    welch = [welch_difference(x, y) for x, y in zip(a, b, strict=True)]
    def covered(found):
        return np.mean([e.low <= effect <= e.high for e in found])

    assert 0.94 <= covered(paired) <= 0.96 and covered(welch) >= 0.95
    width = np.median([e.high - e.low for e in paired]) / np.median([e.high - e.low for e in welch])
    assert width < 0.2
    assert np.mean([superiority(e).outcome == "reproduced" for e in paired]) > 0.7
    assert np.mean([superiority(e).outcome == "reproduced" for e in welch]) < 0.1


def test_paired_interval_by_hand():
    d = [4.0, 1.0, 7.0]
    effect = paired_difference(d)
    se = np.std(d, ddof=1) / math.sqrt(3)
    assert effect.point == pytest.approx(4.0) and effect.se == pytest.approx(se)
    assert effect.half_width == pytest.approx(4.302652729911275 * se)  # t(0.975, 2)
    # one-sided p against "at most 0": the t distribution's tail at 4 / se with 2 df
    from scipy.stats import t as student_t

    assert effect.p_above(0.0) == pytest.approx(student_t.sf(4.0 / se, 2))


@pytest.mark.parametrize("make, expected", [
    (lambda: paired_difference(standardized(3)), 34),  # paired, d / s_d = 0.5
    (lambda: welch_difference(standardized(3), standardized(3)), 64),  # two groups, d / s = 0.5
])
def test_seeds_at_80_percent_power_match_the_textbook(make, expected):
    """Cohen's tables (and G*Power): 34 pairs, 64 per group, at effect size 0.5, 5% two-sided."""
    assert seeds_for_power(make(), 0.5) == expected


def test_seeds_at_80_percent_power_by_monte_carlo():
    """At the seeds it asks for, simulated campaigns at the observed effect and spread decide
    the row about 80% of the time; one seed fewer, less."""
    effect = paired_difference(2.0 + 4.0 * standardized(3))  # effect 2, paired SD 4
    n = seeds_for_power(effect, 2.0)
    rng = np.random.default_rng(3)

    def decided(seeds: int) -> float:
        d = rng.normal(2.0, 4.0, (6000, seeds))
        return float(np.mean([paired_difference(x).low > 0 for x in d]))

    assert n == 34 and 0.79 <= decided(n) <= 0.83 and decided(n - 4) < 0.78


def test_over_tasks_power_stops_where_the_tasks_disagree():
    """Tasks whose effects differ far more than seeds could explain: no seed count decides the
    mean over tasks, and the row says more tasks would."""
    per_task = [paired_difference(p + 0.1 * standardized(3)) for p in (-40.0, 45.0, 1.0)]
    verdict = superiority(tasks_difference(per_task))
    assert verdict.outcome == "inconclusive" and verdict.seeds_needed is None
    assert verdict.why.endswith("more tasks would")


def test_holm_on_a_constructed_family():
    p = [0.01, 0.04, 0.03, 0.005]
    # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1: 0.02, 0.03, 0.06, 0.04 -> running max
    assert holm(p) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5]) == [0.5] and holm([]) == []


def test_holm_decisions_in_the_claims():
    """Three tasks each reproduced on their own at p ~ 0.03; as a family of 4 rows, Holm keeps
    only what survives 4 tests."""
    (claim,) = [c for c in load_claims() if c.id == "bc-metaworld"]
    noise = [0.0, 1.0, -1.0]
    runs = [run(task, algo, s, 50.0 + (gain + noise[s] if algo == "preforl" else 0.0))
            for task, gain in (("hammer", 2.5), ("soccer", 2.5), ("sweep", 30.0))
            for s in range(3) for algo in ("preforl", "bc")]
    rows = {row.scope: row for row in build_claims(runs, [claim]).rows}
    assert rows["hammer"].outcome == "reproduced" and 0.01 < rows["hammer"].verdict.p_value < 0.05
    assert rows["hammer"].holm == "inconclusive" and rows["sweep"].holm == "reproduced"


def test_maze2d_is_pooled_on_the_papers_scale():
    """Each maze's goals as % of the paper's PREFORL there, before the mean over mazes."""
    scale = scale_of("maze2d")
    reference = {c.task: c.mean for c in table_cells(3) if c.method == PAPER_NAMES["preforl"]}
    assert scale.factors == pytest.approx({t: 100 / g for t, g in reference.items()})
    assert "umaze 2.22" in scale.unit and scale.bounds == (0.0, None)
    (claim,) = [c for c in load_claims() if c.id == "cpl-maze2d"]
    gains = {"umaze": 1.0, "medium": 0.2, "large": 0.1}
    runs = [run(maze, algo, s, 0.5 + 0.1 * s * (algo == "cpl") + (gain if algo == "preforl" else 0),
                suite="maze2d")
            for maze, gain in gains.items() for s in range(3) for algo in ("preforl", "cpl")]
    rows = {row.scope: row for row in build_claims(runs, [claim]).rows}
    # CPL's seeds score 0.5, 0.6, 0.7: each maze's difference is its gain - 0.1 goals
    expected = np.mean([100 * (g - 0.1) / reference[m] for m, g in gains.items()])
    assert rows["3 tasks"].effect.point == pytest.approx(expected)
    assert rows["umaze"].effect.point == pytest.approx(0.9)  # a maze's own row: raw goals
    assert rows["3 tasks"].unit == scale.unit


def _model(rho: float, bounded: bool) -> PairModel:
    means = np.array([40.0, 55.0, 70.0, 30.0])
    return PairModel("toy", ("a", "b", "c", "d"), means + 5, np.full(4, 12.0), means,
                     np.full(4, 10.0), np.full(4, rho), np.full(4, 2.0 if bounded else 0.0),
                     (0.0, 100.0) if bounded else (None, None), paired=True)


def test_coverage_is_nominal_where_the_model_is_the_ts_own():
    """Normal, continuous, unbounded scores: a paired t interval is exact, so the simulation
    must find 95% (a check of the simulation itself); Welch's, with independent sides, is
    near it (slightly conservative at 3 seeds); with correlated sides Welch's ignores the
    correlation and over-covers."""
    found = {(c.method, c.row): c for c in coverage(_model(0.0, bounded=False), 3, 3000, seed=1)}
    assert found[("paired t", "task")].coverage == pytest.approx(0.95, abs=0.01)
    assert 0.94 <= found[("Welch t", "task")].coverage <= 0.975
    correlated = {(c.method, c.row): c for c in coverage(_model(0.6, bounded=False), 3, 3000,
                                                          seed=1)}
    paired, welch = correlated[("paired t", "task")], correlated[("Welch t", "task")]
    assert paired.coverage == pytest.approx(0.95, abs=0.01) and welch.coverage > 0.97
    assert paired.width < welch.width and paired.used and not welch.used
    assert correlated[("t over tasks", "aggregate")].used


def test_the_rules_coverage_at_3_seeds_on_the_archived_campaign(capsys):
    """The issue's bar: the rule the report applies covers at least 0.93 at 3 seeds, per task
    and over tasks, on campaigns simulated from the committed Table 4 archive."""
    assert calibrate(["--archive", str(ROOT / ARCHIVE), "--seeds", "3", "--campaigns", "400",
                      "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {tuple(sorted(line)) for line in lines} == {
        ("coverage", "method", "pair", "row", "rows", "seeds", "used", "width")}
    used = {line["row"]: line for line in lines if line["used"]}
    assert used["task"]["method"] == "paired t" and used["aggregate"]["method"] == "t over tasks"
    assert used["task"]["coverage"] >= 0.93 and used["aggregate"]["coverage"] >= 0.93
    # the earlier rule, for the record: the IQM's percentile bootstrap under-covers at 3 seeds
    (iqm,) = [line for line in lines if line["method"] == "IQM stratified bootstrap"]
    assert iqm["coverage"] < used["aggregate"]["coverage"]


def test_calibrate_refuses_bad_input(tmp_path, capsys):
    assert calibrate(["--archive", str(tmp_path / "none.jsonl")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert calibrate(["--archive", str(tmp_path / "none.jsonl"), "--seeds", "1,3"]) == 2
    assert "--seeds must be whole numbers >= 2" in capsys.readouterr().err

