"""The numpy oracle itself, against a naive per-triangle Python implementation."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.spatial import closest_points_bruteforce

from .conftest import degenerate_mesh, random_soup
from .naive import closest_distances


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_oracle_matches_naive_ericson(seed):
    rng = np.random.default_rng(seed)
    v, f = random_soup(rng, 30, 25)
    q = rng.normal(size=(40, 3)) * 2
    q[:5] = v[f[:5, 0]]  # on vertices
    q[5:10] = (v[f[5:10, 0]] + v[f[5:10, 1]]) / 2  # on edges
    res = closest_points_bruteforce(v, f, q)
    np.testing.assert_allclose(res.distances, closest_distances(v, f, q), rtol=1e-10, atol=1e-13)
    # its points are consistent with its distances
    np.testing.assert_allclose(np.linalg.norm(res.points - q, axis=1), res.distances, rtol=1e-10, atol=1e-13)


def test_oracle_on_zero_area_triangles_matches_segments():
    rng = np.random.default_rng(5)
    v, f = degenerate_mesh(rng)
    zero = f[-50:]  # the degenerate additions (needles excluded below)
    vv = v[zero]
    area2 = np.linalg.norm(np.cross(vv[:, 1] - vv[:, 0], vv[:, 2] - vv[:, 0]), axis=1)
    zero = zero[area2 == 0]
    assert len(zero) > 10
    q = rng.normal(size=(30, 3)) * 3
    res = closest_points_bruteforce(v, zero, q)
    np.testing.assert_allclose(res.distances, closest_distances(v, zero, q, segments_only=True), rtol=1e-10, atol=1e-13)
