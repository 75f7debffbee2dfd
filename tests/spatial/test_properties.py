"""Property tests (hypothesis): the trees equal brute force on arbitrary small meshes."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.spatial import CovarianceTree, KDTree, Octree, closest_points_bruteforce

from .helpers import assert_valid_closest

coords = st.floats(-100, 100, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def meshes_and_queries(draw):
    n_v = draw(st.integers(1, 12))
    # snap some coordinates to a coarse grid to provoke ties, shared planes and zero areas
    v = draw(arrays(np.float64, (n_v, 3), elements=coords))
    if draw(st.booleans()):
        v = np.round(v / 25.0) * 25.0
    n_f = draw(st.integers(1, 20))
    f = draw(arrays(np.int64, (n_f, 3), elements=st.integers(0, n_v - 1)))
    q = draw(arrays(np.float64, (draw(st.integers(1, 15)), 3), elements=coords))
    return v, f, q


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(meshes_and_queries(), st.integers(1, 6))
def test_trees_equal_bruteforce(case, leaf_size):
    v, f, q = case
    ref = closest_points_bruteforce(v, f, q)
    for cls in (CovarianceTree, KDTree, Octree):
        tree = cls(v, f, leaf_size=leaf_size)
        res = tree.closest_points(q)
        assert_valid_closest(res, v, f, q, ref.distances)
        # hints from the oracle's faces change nothing
        warm = tree.closest_points(q, hint_faces=ref.faces)
        np.testing.assert_allclose(warm.distances, res.distances, rtol=1e-12, atol=1e-12)
