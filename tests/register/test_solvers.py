import numpy as np
import pytest

from pipeline.register import solvers as sv
from pipeline.register.init import so3_samples


def _random_T(rng, scale_range=(0.1, 10)):
    s = float(np.exp(rng.uniform(*np.log(scale_range))))
    return sv.make_similarity(s, so3_samples(1, int(rng.integers(1 << 30)))[0], rng.normal(scale=30, size=3))


def test_umeyama_recovers_exact_similarity():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = _random_T(rng)
        p = rng.normal(size=(50, 3)) * [10, 3, 1]
        w = rng.random(50)
        est = sv.umeyama(p, sv.apply(T, p), w)
        np.testing.assert_allclose(est, T, atol=1e-9 * max(1, np.abs(T).max()))


def test_umeyama_ignores_zero_weight_outliers():
    rng = np.random.default_rng(1)
    T = _random_T(rng)
    p = rng.normal(size=(40, 3))
    q = sv.apply(T, p)
    q[:10] += rng.normal(scale=100, size=(10, 3))
    w = np.r_[np.zeros(10), np.ones(30)]
    np.testing.assert_allclose(sv.umeyama(p, q, w), T, atol=1e-8 * np.abs(T).max())


def test_umeyama_rejects_degenerate():
    with pytest.raises(ValueError):
        sv.umeyama(np.zeros((5, 3)), np.zeros((5, 3)))
    line = np.outer(np.arange(6.0), [1, 2, 3])
    with pytest.raises(ValueError):
        sv.umeyama(line, line)


def test_inverse_and_decomposition_roundtrip():
    rng = np.random.default_rng(2)
    for _ in range(20):
        T = _random_T(rng)
        np.testing.assert_allclose(T @ sv.invert_similarity(T), np.eye(4), atol=1e-10)
        s, R, t = sv.decompose_similarity(T)
        np.testing.assert_allclose(sv.make_similarity(s, R, t), T, atol=1e-12 * np.abs(T).max())
        assert abs(np.linalg.det(R) - 1) < 1e-12
    with pytest.raises(ValueError):
        sv.decompose_similarity(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_rodrigues_matches_angle():
    rng = np.random.default_rng(3)
    for _ in range(10):
        w = rng.normal(size=3)
        R = sv.rodrigues(w)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert abs(sv.rotation_angle_deg(R) - np.degrees(np.linalg.norm(w) % (2 * np.pi))) < 1e-6 or np.linalg.norm(w) > np.pi


def test_point_to_plane_step_converges_on_curved_surface():
    """Iterating the linearised step with exact normals of a sphere-plus-ellipsoid converges."""
    rng = np.random.default_rng(4)
    # points on an ellipsoid: closest points are not trivial, so use known correspondences
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = d * [30, 20, 10]
    n = d / np.array([30, 20, 10]) ** 2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    T_small = sv.make_similarity(1.03, sv.rodrigues(np.radians([2, -1, 3])), [0.5, -0.3, 0.2])
    x = sv.apply(sv.invert_similarity(T_small), q)  # the cloud, displaced
    T = np.eye(4)
    for _ in range(15):
        xt = sv.apply(T, x)
        T = sv.point_to_plane_step(xt, q, n, np.ones(len(q))) @ T
    np.testing.assert_allclose(sv.apply(T, x), q, atol=1e-6)
