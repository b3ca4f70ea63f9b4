"""Action-based (eq. 4) and state-based (eq. 5) degradation in preforl.degrade."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from preforl.degrade import MIN_IVF_POOL, StateDegrader, degrade_actions

# ---------------------------------------------------------------- action-based degradation


def test_action_noise_statistics():
    low = torch.tensor([-100.0, -50.0, 0.0], dtype=torch.float64)
    high = torch.tensor([100.0, 50.0, 400.0], dtype=torch.float64)
    base = torch.tensor([3.0, -2.0, 200.0], dtype=torch.float64)
    actions = base.expand(200_000, 3).clone()
    sigma = 0.01
    gen = torch.Generator().manual_seed(0)
    out = degrade_actions(actions, low, high, sigma, generator=gen)
    assert out.shape == actions.shape and out.dtype == torch.float64
    noise = out - actions
    expected_std = sigma * (high - low)  # [2, 1, 4]: far from the bounds, so no clipping
    n = actions.shape[0]
    assert torch.all(noise.mean(0).abs() < 5 * expected_std / n**0.5)
    torch.testing.assert_close(noise.std(0), expected_std, rtol=0.01, atol=0.0)
    # independent dimensions
    corr = torch.corrcoef(noise.T)
    assert torch.all((corr - torch.eye(3, dtype=torch.float64)).abs() < 0.02)


def test_action_noise_is_clipped_to_bounds():
    low = torch.tensor([-1.0, 0.0])
    high = torch.tensor([1.0, 0.5])
    actions = torch.stack([low, high]).repeat(5000, 1)  # sitting on the bounds
    out = degrade_actions(actions, low, high, sigma=0.5, generator=torch.Generator().manual_seed(1))
    assert torch.all(out >= low) and torch.all(out <= high)
    # a good share lands exactly on a bound (clipped), the rest strictly inside
    on_bound = (out == low) | (out == high)
    assert 0.3 < on_bound.float().mean() < 0.9


def test_action_noise_generator_reproducible_and_shapes():
    low, high = -torch.ones(4), torch.ones(4)
    actions = torch.zeros(3, 7, 4)
    a = degrade_actions(actions, low, high, 0.1, generator=torch.Generator().manual_seed(5))
    b = degrade_actions(actions, low, high, 0.1, generator=torch.Generator().manual_seed(5))
    c = degrade_actions(actions, low, high, 0.1, generator=torch.Generator().manual_seed(6))
    assert a.shape == (3, 7, 4) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert torch.equal(actions, torch.zeros(3, 7, 4))  # input untouched


@pytest.mark.parametrize("sigma", [0.0, -0.01, float("nan")])
def test_action_noise_rejects_bad_sigma(sigma):
    with pytest.raises(ValueError, match="sigma"):
        degrade_actions(torch.zeros(2, 2), -torch.ones(2), torch.ones(2), sigma)


def test_action_noise_rejects_bad_bounds():
    with pytest.raises(ValueError, match="low and high"):
        degrade_actions(torch.zeros(2, 3), -torch.ones(2), torch.ones(2), 0.1)
    with pytest.raises(ValueError, match="high must be >= low"):
        degrade_actions(torch.zeros(2, 2), torch.ones(2), -torch.ones(2), 0.1)


# ---------------------------------------------------------------- state-based degradation


def _reference(pool_states, pool_actions, pool_scores, states, scores, k, margin):
    """Brute-force float64 version of eq. 5 with the margin rule."""
    p = pool_states.astype(np.float64)
    q = states.astype(np.float64)
    dist = (q**2).sum(1)[:, None] + (p**2).sum(1)[None, :] - 2 * q @ p.T
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]
    actions = np.zeros((len(q), pool_actions.shape[1]))
    found = np.zeros(len(q), dtype=bool)
    for i, row in enumerate(nearest):
        for j in row:
            if pool_scores[j] <= scores[i] - margin * abs(scores[i]):
                actions[i], found[i] = pool_actions[j], True
                break
    return actions, found


def _random_pool(n, obs_dim, act_dim, seed):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
    scores = rng.normal(size=n).astype(np.float32)
    return states, actions, scores


def test_flat_matches_bruteforce_reference():
    states, actions, scores = _random_pool(2000, 6, 3, seed=0)
    rng = np.random.default_rng(1)
    q = (states[rng.integers(0, 2000, 300)] + rng.normal(0, 0.3, (300, 6))).astype(np.float32)
    qs = rng.normal(size=300).astype(np.float32)
    degrader = StateDegrader(states, actions, scores, index="flat", margin=0.1)
    assert degrader.index_type == "flat"
    got_a, got_f = degrader.degrade(q, qs)
    ref_a, ref_f = _reference(states, actions, scores, q, qs, k=10, margin=0.1)
    assert 0.2 < ref_f.mean() < 1.0  # both outcomes are exercised
    np.testing.assert_array_equal(got_f, ref_f)
    np.testing.assert_array_equal(got_a[got_f], ref_a[ref_f].astype(np.float32))
    assert np.all(got_a[~got_f] == 0)


def test_ivfflat_full_probe_matches_reference_and_default_recall():
    n = MIN_IVF_POOL + 2000
    rng = np.random.default_rng(2)
    centres = rng.normal(0, 4, size=(30, 8))
    states = (centres[rng.integers(0, 30, n)] + rng.normal(size=(n, 8))).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    scores = rng.normal(size=n).astype(np.float32)
    q = (states[rng.integers(0, n, 400)] + rng.normal(0, 0.2, (400, 8))).astype(np.float32)
    qs = rng.normal(size=400).astype(np.float32)

    exhaustive = StateDegrader(states, actions, scores, nprobe=100_000)
    assert exhaustive.index_type == "ivfflat" and exhaustive.nprobe == exhaustive.nlist
    got_a, got_f = exhaustive.degrade(q, qs)
    ref_a, ref_f = _reference(states, actions, scores, q, qs, k=10, margin=0.1)
    np.testing.assert_array_equal(got_f, ref_f)
    np.testing.assert_array_equal(got_a[got_f], ref_a[ref_f].astype(np.float32))

    default = StateDegrader(states, actions, scores)  # nprobe 10
    assert default.nprobe == 10
    exact_top1 = exhaustive.search(q, k=1)[1][:, 0]
    approx_top1 = default.search(q, k=1)[1][:, 0]
    assert (exact_top1 == approx_top1).mean() >= 0.9
    # deterministic: the same inputs build the same index
    again = StateDegrader(states, actions, scores)
    np.testing.assert_array_equal(again.search(q)[1], default.search(q)[1])


def test_small_pool_falls_back_to_flat():
    states, actions, scores = _random_pool(500, 4, 2, seed=3)
    degrader = StateDegrader(states, actions, scores)  # index="ivfflat" requested
    assert degrader.index_type == "flat" and degrader.nlist is None


def _line_pool(pool_scores, pool_actions=None):
    """Pool states at x = 1, 2, 3, ... on a line; the query sits at x = 0."""
    n = len(pool_scores)
    states = np.zeros((n, 2), dtype=np.float32)
    states[:, 0] = np.arange(1, n + 1)
    if pool_actions is None:
        pool_actions = np.arange(n, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    return states, pool_actions, np.asarray(pool_scores, dtype=np.float32)


def test_margin_skips_nearest_when_its_score_is_too_high():
    # query score 2, margin 0.25 -> threshold 1.5. Nearest has 1.75 (only 12.5% lower),
    # the second exactly 1.5 (boundary, qualifies), the third 0 (qualifies, but farther).
    degrader = StateDegrader(*_line_pool([1.75, 1.5, 0.0]), index="flat", margin=0.25)
    actions, found = degrader.degrade(np.zeros((1, 2), np.float32), np.array([2.0]))
    assert found.tolist() == [True]
    np.testing.assert_array_equal(actions[0], [1.0, 1.0])  # action of pool row 1


def test_margin_uses_absolute_score_for_negative_scores():
    # query score -2, margin 0.25 -> threshold -2.5. -2.25 is lower but not by 25% of |s|.
    degrader = StateDegrader(*_line_pool([-2.25, -2.5, -3.0]), index="flat", margin=0.25)
    actions, found = degrader.degrade(np.zeros((1, 2), np.float32), np.array([-2.0]))
    assert found.tolist() == [True]
    np.testing.assert_array_equal(actions[0], [1.0, 1.0])


def test_neighbours_of_the_query_own_group_never_qualify():
    # Pool = D+ itself (no D-): the query is pool row 0 (its own trajectory, group 7) with
    # score 0, which every zero-score row satisfies. Its own rows must be skipped.
    pool = _line_pool([0.0, 0.0, 0.0])
    degrader = StateDegrader(*pool, index="flat", pool_groups=np.array([7, 7, 3]))
    actions, found = degrader.degrade(np.zeros((1, 2), np.float32), np.array([0.0]),
                                      groups=np.array([7]))
    assert found.tolist() == [True]
    np.testing.assert_array_equal(actions[0], [2.0, 2.0])  # row 2, the nearest of group 3
    alone = StateDegrader(*pool, index="flat", pool_groups=np.array([7, 7, 7]))
    assert alone.degrade(np.zeros((1, 2), np.float32), np.array([0.0]),
                         groups=np.array([7]))[1].tolist() == [False]


def test_no_qualifying_neighbour_is_not_found():
    degrader = StateDegrader(*_line_pool([5.0, 4.0, 3.0]), index="flat", margin=0.1)
    actions, found = degrader.degrade(np.zeros((2, 2), np.float32), np.array([3.0, 1.0]))
    assert found.tolist() == [False, False]
    assert np.all(actions == 0)


def test_only_n_neighbors_are_considered():
    # the only qualifying state is the 4th nearest; with n_neighbors=3 it is out of reach
    pool = _line_pool([9.0, 9.0, 9.0, 0.0])
    q, s = np.zeros((1, 2), np.float32), np.array([1.0])
    assert StateDegrader(*pool, index="flat", n_neighbors=3).degrade(q, s)[1].tolist() == [False]
    assert StateDegrader(*pool, index="flat", n_neighbors=4).degrade(q, s)[1].tolist() == [True]


def test_missing_neighbours_never_wrap_to_the_last_pool_row():
    # Two far-apart clusters, one IVF list each; probing one list returns fewer than k
    # neighbours, padded with -1. Only the last pool row (in the other cluster) qualifies,
    # so a -1 that wrapped around (numpy index -1) would wrongly report it as found.
    rng = np.random.default_rng(4)
    near = rng.normal(0, 1, (500, 3))
    far = rng.normal(0, 1, (500, 3)) + 1000.0
    states = np.concatenate([near, far]).astype(np.float32)
    actions = rng.uniform(-1, 1, (1000, 2)).astype(np.float32)
    scores = np.full(1000, 10.0, dtype=np.float32)
    scores[-1] = -10.0
    degrader = StateDegrader(states, actions, scores, nlist=2, nprobe=1, n_neighbors=600)
    q = np.zeros((1, 3), np.float32)
    assert (degrader.search(q)[1] == -1).any()  # the premise: FAISS returned missing slots
    _, found = degrader.degrade(q, np.array([1.0]))
    assert found.tolist() == [False]


def test_torch_in_torch_out_numpy_in_numpy_out_and_leading_shapes():
    states, actions, scores = _random_pool(1500, 5, 3, seed=5)
    degrader = StateDegrader(states, actions, scores, index="flat")
    rng = np.random.default_rng(6)
    q = rng.normal(size=(4, 7, 5)).astype(np.float32)
    qs = rng.normal(size=(4, 7)).astype(np.float32)

    np_a, np_f = degrader.degrade(q, qs)
    assert isinstance(np_a, np.ndarray) and np_a.shape == (4, 7, 3)
    assert isinstance(np_f, np.ndarray) and np_f.shape == (4, 7) and np_f.dtype == bool
    flat_a, flat_f = degrader.degrade(q.reshape(-1, 5), qs.reshape(-1))
    np.testing.assert_array_equal(np_a.reshape(-1, 3), flat_a)
    np.testing.assert_array_equal(np_f.reshape(-1), flat_f)

    t_a, t_f = degrader.degrade(torch.from_numpy(q).double(), torch.from_numpy(qs))
    assert isinstance(t_a, torch.Tensor) and t_a.dtype == torch.float64 and t_a.shape == (4, 7, 3)
    assert isinstance(t_f, torch.Tensor) and t_f.dtype == torch.bool and t_f.shape == (4, 7)
    np.testing.assert_array_equal(t_a.numpy(), np_a.astype(np.float64))
    np.testing.assert_array_equal(t_f.numpy(), np_f)


def test_the_whole_pool_in_one_call_matches_per_batch_calls():
    """The neighbour table of a dataset (every row degraded once, as training does) is what
    degrading its rows batch by batch gives, in numpy and in torch."""
    states, actions, scores = _random_pool(1200, 4, 2, seed=7)
    degrader = StateDegrader(
        torch.from_numpy(states), torch.from_numpy(actions), torch.from_numpy(scores), index="flat"
    )
    table_a, table_f = degrader.degrade(states, scores)  # the pool queried against itself
    assert table_a.shape == (1200, 2) and table_f.shape == (1200,)
    for lo in (0, 500, 1000):
        a, f = degrader.degrade(states[lo:lo + 200], scores[lo:lo + 200])
        np.testing.assert_array_equal(table_a[lo:lo + 200], a)
        np.testing.assert_array_equal(table_f[lo:lo + 200], f)
    assert 0.0 < table_f.mean() < 1.0
    t_a, t_f = degrader.degrade(torch.from_numpy(states), torch.from_numpy(scores))
    assert t_a.dtype == torch.float32 and t_f.dtype == torch.bool and t_a.shape == (1200, 2)
    np.testing.assert_array_equal(t_a.numpy(), table_a)
    np.testing.assert_array_equal(t_f.numpy(), table_f)


def test_input_validation():
    states, actions, scores = _random_pool(100, 3, 2, seed=8)
    with pytest.raises(ValueError, match="empty pool"):
        StateDegrader(states[:0], actions[:0], scores[:0])
    with pytest.raises(ValueError, match="pool_actions"):
        StateDegrader(states, actions[:-1], scores)
    with pytest.raises(ValueError, match="pool_scores"):
        StateDegrader(states, actions, scores[:-1])
    bad = states.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="pool_states contains NaN"):
        StateDegrader(bad, actions, scores)
    with pytest.raises(ValueError, match="index must be one of"):
        StateDegrader(states, actions, scores, index="hnsw")
    with pytest.raises(ValueError, match="n_neighbors"):
        StateDegrader(states, actions, scores, n_neighbors=0)

    degrader = StateDegrader(states, actions, scores, index="flat")
    with pytest.raises(ValueError, match="scores must have shape"):
        degrader.degrade(states[:5], scores[:4])
    with pytest.raises(ValueError, match=r"states must be \(\.\.\., 3\)"):
        degrader.degrade(states[:5, :2], scores[:5])
    nan_scores = scores[:5].copy()
    nan_scores[2] = np.nan
    with pytest.raises(ValueError, match="scores contains NaN"):
        degrader.degrade(states[:5], nan_scores)
