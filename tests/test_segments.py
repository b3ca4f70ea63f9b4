"""Σ(τ, k): strictly increasing indices inside one contiguous window, masking short ones."""

import pytest
import torch

from preforl.segments import sample_segments


def test_indices_strictly_increasing_inside_a_window():
    lengths = torch.tensor([500, 300, 250, 1000] * 64)
    starts = torch.cat([torch.zeros(1, dtype=torch.long), lengths.cumsum(0)[:-1]])
    g = torch.Generator().manual_seed(0)
    rows, mask = sample_segments(starts, lengths, k=100, window=200, generator=g)
    assert rows.shape == (256, 100) and mask.all()
    local = rows - starts[:, None]
    assert (local.diff(dim=1) > 0).all()
    assert (local[:, 0] >= 0).all() and (local[:, -1] < lengths).all()
    assert (local[:, -1] - local[:, 0] < 200).all()  # inside one window of 200 steps


def test_window_equal_to_k_gives_contiguous_segments():
    lengths = torch.tensor([50] * 32)
    starts = torch.arange(32) * 50
    rows, mask = sample_segments(starts, lengths, k=10, window=10,
                                 generator=torch.Generator().manual_seed(1))
    assert (rows.diff(dim=1) == 1).all() and mask.all()


def test_every_window_position_and_index_is_reachable():
    # T=6, window=4, k=2: windows start at 0..2; every index 0..5 must appear.
    lengths = torch.full((4000,), 6)
    starts = torch.zeros(4000, dtype=torch.long)
    rows, _ = sample_segments(starts, lengths, k=2, window=4,
                              generator=torch.Generator().manual_seed(2))
    assert set(rows.flatten().tolist()) == set(range(6))
    gap = rows[:, 1] - rows[:, 0]
    assert set(gap.tolist()) == {1, 2, 3}
    # Uniform k-subsets of a 4-step window: gaps 1, 2, 3 in proportion 3 : 2 : 1.
    freq = torch.bincount(gap, minlength=4)[1:].float() / len(gap)
    assert torch.allclose(freq, torch.tensor([3, 2, 1]) / 6, atol=0.03)


def test_short_trajectories_are_masked_not_repeated():
    lengths = torch.tensor([3, 100, 7])
    starts = torch.tensor([0, 3, 103])
    rows, mask = sample_segments(starts, lengths, k=10, window=200,
                                 generator=torch.Generator().manual_seed(3))
    assert mask[0].tolist() == [True] * 3 + [False] * 7
    assert rows[0, :3].tolist() == [0, 1, 2]
    assert mask[1].all()
    assert mask[2].sum() == 7 and rows[2, :7].tolist() == list(range(103, 110))
    assert (rows[2, 7:] == 109).all()  # padding stays a valid row of the same trajectory


def test_seeded_generator_reproduces():
    lengths = torch.tensor([400, 120])
    starts = torch.tensor([0, 400])
    a = sample_segments(starts, lengths, k=20, window=50, generator=torch.Generator().manual_seed(5))
    b = sample_segments(starts, lengths, k=20, window=50, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a[0], b[0])


def test_bad_sizes():
    with pytest.raises(ValueError):
        sample_segments(torch.zeros(1, dtype=torch.long), torch.tensor([10]), k=0, window=5)
    with pytest.raises(ValueError):
        sample_segments(torch.zeros(1, dtype=torch.long), torch.tensor([10]), k=6, window=5)
