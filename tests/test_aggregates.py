"""IQM, stratified bootstrap CIs and probability of improvement, each against an independent answer."""

import numpy as np
import pytest
from scipy.stats import mannwhitneyu, trim_mean

from tracking.inference.aggregates import (
    compare,
    iqm,
    probability_of_improvement,
    probability_of_improvement_ci,
    stratified_bootstrap,
    stratified_bootstrap_ci,
)


def test_iqm_hand_checked():
    # sorted: -50 1 | 2 3 5 7 | 10 100  -> mean of the middle four = 17 / 4
    assert iqm(np.array([10, 1, 7, 3, 100, 2, 5, -50], dtype=float)) == pytest.approx(4.25)
    # the same eight values as a (runs x tasks) matrix and as a task mapping
    assert iqm(np.array([[10, 1], [7, 3], [100, 2], [5, -50]], dtype=float)) == pytest.approx(4.25)
    assert iqm({"a": [10, 1, 7], "b": [3, 100, 2, 5, -50]}) == pytest.approx(4.25)


def test_iqm_matches_scipy_trim_mean():
    rng = np.random.default_rng(1)
    for shape in [(7, 3), (10, 5), (3, 1)]:
        x = rng.normal(size=shape) ** 3
        assert iqm(x) == pytest.approx(trim_mean(x.ravel(), 0.25))


def _symmetric_tasks(runs: int, rng: np.random.Generator, centre: float = 2.0) -> dict[str, np.ndarray]:
    # per-task constants symmetric about `centre` plus symmetric noise: the pooled generating
    # distribution is symmetric about `centre`, so its population IQM is exactly `centre`
    return {f"t{k}": centre + k + rng.normal(size=runs) for k in (-1, 0, 1)}


def test_bootstrap_ci_constant_scores_collapse_to_the_value():
    point, low, high = stratified_bootstrap_ci({"a": [3.0] * 5, "b": [3.0] * 4}, reps=200)
    assert (point, low, high) == (3.0, 3.0, 3.0)


def test_bootstrap_ci_covers_the_true_iqm():
    rng = np.random.default_rng(0)
    point, low, high = stratified_bootstrap_ci(_symmetric_tasks(200, rng), reps=1000, seed=0)
    assert low < 2.0 < high
    assert low < point < high
    # frequentist coverage over repeated experiments is close to the nominal 95%
    hits = 0
    for _ in range(40):
        scores = _symmetric_tasks(30, rng)
        _, low, high = stratified_bootstrap_ci(scores, reps=300, seed=int(rng.integers(1 << 30)))
        hits += low <= 2.0 <= high
    assert hits >= 32  # P(Binomial(40, 0.95) < 32) < 0.001


def test_bootstrap_ci_narrows_with_more_runs():
    rng = np.random.default_rng(3)
    widths = []
    for runs in (10, 160):
        _, low, high = stratified_bootstrap_ci(_symmetric_tasks(runs, rng), reps=500, seed=0)
        widths.append(high - low)
    assert widths[1] < widths[0] / 2  # ~ 1/sqrt(16) = 1/4 expected


def test_bootstrap_ci_reproducible_with_seed():
    scores = np.random.default_rng(4).normal(size=(8, 3))
    a = stratified_bootstrap_ci(scores, reps=300, seed=7)
    assert a == stratified_bootstrap_ci(scores, reps=300, seed=7)
    b = stratified_bootstrap_ci(scores, reps=300, seed=8)
    assert a[0] == b[0] and a[1:] != b[1:]
    # an array and the equivalent task mapping give the same interval
    assert a == stratified_bootstrap_ci({f"t{t}": scores[:, t] for t in range(3)}, reps=300, seed=7)


def test_bootstrap_ci_custom_statistic():
    scores = {"a": [1.0, 2.0, 3.0], "b": [10.0, 20.0]}
    point, low, high = stratified_bootstrap_ci(scores, statistic=lambda cols: max(c.max() for c in cols))
    assert point == 20.0 and low <= high <= 20.0


def test_probability_of_improvement_hand_computed():
    assert probability_of_improvement({"a": [1, 3]}, {"a": [2]}) == 0.5
    assert probability_of_improvement({"a": [3, 4]}, {"a": [1, 2]}) == 1.0
    assert probability_of_improvement({"a": [1, 2]}, {"a": [3, 4]}) == 0.0
    # pairs (x, y): (1,1) tie, (1,2) loss, (2,1) win, (2,2) tie  -> (1 + 0.5 + 0.5) / 4
    assert probability_of_improvement({"a": [1, 2]}, {"a": [1, 2]}) == 0.5
    # averaged over tasks, not pooled; tasks only in one set are ignored
    assert probability_of_improvement({"a": [3, 4], "b": [0], "c": [9]}, {"a": [1, 2], "b": [5, 6]}) == 0.5


def test_probability_of_improvement_matches_mann_whitney():
    rng = np.random.default_rng(5)
    x = {t: rng.integers(0, 6, size=n).astype(float) for t, n in (("a", 7), ("b", 4))}
    y = {t: rng.integers(0, 6, size=n).astype(float) for t, n in (("a", 5), ("b", 9))}
    expected = np.mean([mannwhitneyu(x[t], y[t]).statistic / (x[t].size * y[t].size) for t in x])
    assert probability_of_improvement(x, y) == pytest.approx(expected)
    assert probability_of_improvement(x, y) + probability_of_improvement(y, x) == pytest.approx(1.0)


def test_probability_of_improvement_ci():
    x, y = {"a": [5, 6, 7], "b": [9, 9]}, {"a": [1, 2], "b": [0, 3]}
    dominant = probability_of_improvement_ci(x, y, reps=200)
    assert dominant == (1.0, 1.0, 1.0)
    rng = np.random.default_rng(6)
    x = {t: rng.normal(size=50) for t in "abc"}
    y = {t: rng.normal(size=50) for t in "abc"}
    point, low, high = probability_of_improvement_ci(x, y, reps=300, seed=1)
    assert low < 0.5 < high and low < point < high
    assert (point, low, high) == probability_of_improvement_ci(x, y, reps=300, seed=1)
    assert (point, low, high) != probability_of_improvement_ci(x, y, reps=300, seed=2)


def test_compare_reports_both_algorithms_on_common_tasks():
    preforl = {"hopper": [3.0, 4.0, 5.0], "walker": [6.0, 7.0], "only_here": [100.0]}
    baseline = {"hopper": [1.0, 2.0], "walker": [0.0, 1.0, 2.0]}
    out = compare(preforl, baseline, reps=300, seed=0)
    assert out["tasks"] == ["hopper", "walker"]
    assert out["preforl"]["iqm"] == pytest.approx(iqm({"h": [3, 4, 5], "w": [6, 7]}))
    assert out["preforl"]["runs"] == 5 and out["baseline"]["runs"] == 5
    for algo in ("preforl", "baseline"):
        assert out[algo]["low"] <= out[algo]["iqm"] <= out[algo]["high"]
    assert out["probability_of_improvement"] == {"point": 1.0, "low": 1.0, "high": 1.0}
    assert out == compare(preforl, baseline, reps=300, seed=0)


@pytest.mark.parametrize(
    "x, y",
    [({}, {"a": [1.0]}), ({"a": [1.0]}, {"b": [1.0]}), ({"a": []}, {"a": [1.0]}), ({"a": [1.0]}, {"a": []})],
)
def test_errors_on_empty_input(x, y):
    with pytest.raises(ValueError):
        compare(x, y, reps=10)
    with pytest.raises(ValueError):
        probability_of_improvement(x, y)


def test_errors_on_bad_arguments():
    with pytest.raises(ValueError, match="no runs"):
        iqm({"a": [1.0], "b": []})
    with pytest.raises(ValueError, match="no tasks"):
        stratified_bootstrap_ci({})
    with pytest.raises(ValueError, match="non-finite"):
        iqm(np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="reps"):
        stratified_bootstrap_ci({"a": [1.0]}, reps=0)
    with pytest.raises(ValueError, match="confidence"):
        probability_of_improvement_ci({"a": [1.0]}, {"a": [1.0]}, confidence=1.0)


def test_bootstrap_distribution_is_the_intervals_and_may_be_array_valued():
    scores = {"a": [1.0, 5.0, 2.0, 8.0], "b": [3.0, 4.0, 10.0]}
    boot = stratified_bootstrap(scores, iqm, reps=300, seed=5)
    _, low, high = stratified_bootstrap_ci(scores, iqm, reps=300, seed=5)
    assert boot.shape == (300,) and np.percentile(boot, [2.5, 97.5]).tolist() == [low, high]
    both = stratified_bootstrap(scores, lambda cols: np.array([c.mean() for c in cols]), reps=50)
    assert both.shape == (50, 2)  # one resample of each task's runs per row: means in range
    assert np.all((1.0 <= both[:, 0]) & (both[:, 0] <= 8.0) & (3.0 <= both[:, 1]) & (both[:, 1] <= 10.0))
