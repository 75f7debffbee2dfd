import numpy as np

from pipeline.register import matching as mt
from pipeline.spatial import closest_points_bruteforce


def _m(d):
    n = len(d)
    return mt.Matches(np.zeros((n, 3)), d, np.zeros(n, np.int64), np.zeros((n, 3)), np.ones(n), np.inf)


def test_trimming_keeps_fraction():
    d = np.random.default_rng(0).random(1000)
    m = mt.filter_trimmed(_m(d), 0.7)
    assert abs(m.weights.mean() - 0.7) < 0.01
    assert d[m.weights > 0].max() <= d[m.weights == 0].min()


def test_robust_sigma_of_half_normal_with_outliers():
    rng = np.random.default_rng(1)
    d = np.abs(rng.normal(scale=0.1, size=20000))
    d = np.r_[d, rng.uniform(0, 20, 5000)]  # 20 % outliers
    s = mt.robust_sigma(d)
    assert 0.1 < s < 0.13  # the outliers bias it only slightly upwards
    m = mt.filter_sigma(_m(d), 3.0)
    assert 0.75 < m.weights.mean() < 0.85
    m = mt.filter_sigma(_m(d), 3.0, max_distance_mm=0.05)
    assert m.threshold_mm == 0.05


def test_target_matches_agree_with_bruteforce(tube_scene):
    rng = np.random.default_rng(2)
    V, F = tube_scene.tube.vertices, tube_scene.tube.faces
    q = V[rng.choice(len(V), 40)] + rng.normal(scale=2.0, size=(40, 3))
    m = mt.compute_matches(tube_scene.target, q, None, None)
    ref = closest_points_bruteforce(V, F, q)
    np.testing.assert_allclose(m.distances, ref.distances, atol=1e-9)
    # normals are the unit normals of the matched faces
    tri = V[F[m.faces]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(n * m.normals, axis=1)), 1.0, atol=1e-9)
    # area-uniform samples lie on the surface
    r = tube_scene.tree.closest_points(tube_scene.target.samples[:500])
    assert r.distances.max() < 1e-9
