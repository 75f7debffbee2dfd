"""Trees over point clouds (the things are points) against SciPy's cKDTree."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.spatial import STRATEGIES


@pytest.mark.parametrize("cloud", ["gaussian", "lattice_ties", "far_from_origin", "five_points", "duplicates"])
def test_nearest_point_equals_ckdtree(strategy, cloud):
    rng = np.random.default_rng(7)
    if cloud == "gaussian":
        pts = rng.normal(size=(3000, 3))
    elif cloud == "lattice_ties":
        pts = np.stack(np.meshgrid(*[np.arange(12.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    elif cloud == "far_from_origin":
        pts = rng.normal(size=(2000, 3)) + 1e6
    elif cloud == "five_points":
        pts = rng.normal(size=(5, 3))
    else:
        pts = np.repeat(rng.normal(size=(300, 3)), 4, axis=0)
    q = np.concatenate([pts[:50], pts.mean(0) + rng.normal(size=(500, 3)) * pts.std() * 1.5,
                        np.round(rng.uniform(0, 11, (100, 3))) + 0.5])
    tree = strategy.from_points(pts, leaf_size=4)
    res = tree.closest_points(q)
    d_ref, _ = cKDTree(pts).query(q)
    np.testing.assert_allclose(res.distances, d_ref, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(pts).max()))
    # the returned index is a nearest point (ties allowed)
    np.testing.assert_allclose(np.linalg.norm(pts[res.faces] - q, axis=1), res.distances, rtol=1e-12)
    np.testing.assert_array_equal(res.points, pts[res.faces])
    np.testing.assert_array_equal(res.barycentric, np.tile([1.0, 0.0, 0.0], (len(q), 1)))
    assert tree.n_faces == len(pts)


def test_point_hints_and_max_distance():
    rng = np.random.default_rng(8)
    pts = rng.normal(size=(5000, 3))
    q = rng.normal(size=(6000, 3))
    tree = STRATEGIES["CovarianceTree"].from_points(pts)
    cold = tree.closest_points(q)
    warm = tree.closest_points(q + 1e-3, hint_faces=cold.faces)
    np.testing.assert_allclose(warm.distances, tree.closest_points(q + 1e-3).distances, rtol=1e-14)
    lim = tree.closest_points(q, max_distance=0.1)
    inside = cold.distances <= 0.1
    np.testing.assert_array_equal(lim.faces[inside], cold.faces[inside])
    assert (lim.faces[~inside] == -1).all()
