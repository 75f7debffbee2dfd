"""pipeline.sampling.subsample_indices: the one random subset of the report and the registration."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.sampling import subsample_indices


@pytest.mark.parametrize("n,k", [(0, 5), (1, 1), (7, 3), (1000, 999), (50_000, 1234)])
def test_a_sorted_subset_of_k_distinct_indices(n, k):
    idx = subsample_indices(n, k, 0)
    assert len(idx) == min(n, k) and np.all(np.diff(idx) > 0)
    assert len(idx) == 0 or (idx[0] >= 0 and idx[-1] < n)


@pytest.mark.parametrize("k", [0, -3, 10, 11])
def test_no_limit_or_enough_keeps_every_index(k):
    np.testing.assert_array_equal(subsample_indices(10, k, 0), np.arange(10))


def test_seed_and_generator_draw_the_same_stream():
    # a seed is one fresh generator; a generator is advanced (successive subsets differ, states agree)
    np.testing.assert_array_equal(subsample_indices(500, 40, 7), subsample_indices(500, 40, np.random.default_rng(7)))
    g, ref = np.random.default_rng(3), np.random.default_rng(3)
    a, b = subsample_indices(500, 40, g), subsample_indices(500, 40, g)
    np.testing.assert_array_equal(a, np.sort(ref.choice(500, size=40, replace=False)))
    np.testing.assert_array_equal(b, np.sort(ref.choice(500, size=40, replace=False)))
    assert not np.array_equal(a, b) and g.bit_generator.state == ref.bit_generator.state


def test_uniform():
    counts = np.bincount(np.concatenate([subsample_indices(20, 5, s) for s in range(4000)]), minlength=20)
    assert np.all(np.abs(counts / 4000 - 0.25) < 0.03)  # each index in 1/4 of the subsets (sd 0.007)
