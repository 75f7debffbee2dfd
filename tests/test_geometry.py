"""Transform helpers: Umeyama against known similarities, T * T^-1 = I."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry import apply, decompose_similarity, invert, make_similarity, random_rotation, rotation_angle_deg, umeyama


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_similarity(seed):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    s = float(np.exp(rng.uniform(np.log(0.1), np.log(10))))
    t = rng.uniform(-50, 50, 3)
    T = make_similarity(s, R, t)
    src = rng.normal(size=(50, 3))
    est = umeyama(src, apply(T, src))
    np.testing.assert_allclose(est, T, atol=1e-9 * max(1, s))
    s2, R2, t2 = decompose_similarity(est)
    assert s2 == pytest.approx(s) and rotation_angle_deg(R2.T @ R) < 1e-5  # arccos near 1 resolves ~1e-6 deg


def test_invert_round_trip():
    rng = np.random.default_rng(1)
    T = make_similarity(3.0, random_rotation(rng), [1, 2, 3])
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert(invert(T)), T, atol=1e-12)


def test_rotation_is_proper_and_orthonormal():
    R = random_rotation(np.random.default_rng(2))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_umeyama_rejects_bad_shapes():
    with pytest.raises(ValueError):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
