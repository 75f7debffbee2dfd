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


@pytest.mark.parametrize("width", [1e-4, 1e-9, 1e-11, 1e-13])
def test_engine_and_oracle_on_needles_match_exact_arithmetic(width):
    """Needles (width relative to length) against exact rational arithmetic: the engine to 1e-9
    relative; the oracle never reports a distance shorter than the exact one, and is exact up to
    the needle's width."""
    from pipeline.spatial import CovarianceTree

    from .naive import exact_distance_squared

    rng = np.random.default_rng(9)
    v, f = [], []
    for i in range(12):
        a, d = rng.normal(size=3) * 3, rng.normal(size=3)
        e = np.cross(d, rng.normal(size=3))
        e /= np.linalg.norm(e)
        v += [a, a + d, a + rng.uniform(0, 1) * d + width * np.linalg.norm(d) * e]
        f.append([3 * i, 3 * i + 1, 3 * i + 2])
    v, f = np.array(v), np.array(f)
    q = v[rng.integers(0, len(v), 25)] + rng.normal(size=(25, 3)) * rng.choice([1e-6, 1e-3, 1.0], size=(25, 1))
    exact = np.array([float(min(exact_distance_squared(p, *v[t]) for t in f)) ** 0.5 for p in q])
    # absolute floor: float64 resolution of the coordinates (|x| ~ 10)
    atol = 1e-13 * np.abs(np.concatenate([v, q])).max()
    res = CovarianceTree(v, f).closest_points(q)
    np.testing.assert_allclose(res.distances, exact, rtol=1e-9, atol=atol)
    ref = closest_points_bruteforce(v, f, q)
    assert (ref.distances >= exact * (1 - 1e-12) - atol).all()
    np.testing.assert_allclose(ref.distances, exact, rtol=1e-9, atol=atol + 4 * width * 3)
