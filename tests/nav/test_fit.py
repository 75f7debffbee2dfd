"""Robust similarity of SfM to tracked cameras: accuracy, outliers, straight paths, disagreement."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.geometry import apply, decompose_similarity, make_similarity, random_rotation, rotation_angle_deg, umeyama
from pipeline.nav.fit import fit_tracker_similarity


def _scene(rng, n=50, straight=False, pos_noise=0.5, rot_noise_deg=0.5):
    """Tracked cameras (mm) along a curved (or straight) path and the same cameras in an SfM frame."""
    s_true = rng.uniform(0.05, 20.0)
    T_trk_from_sfm = make_similarity(s_true, random_rotation(rng), rng.normal(size=3) * 50)
    u = np.linspace(0, 1, n)
    path = np.stack([30 * u, 0 * u if straight else 6 * np.sin(3 * u), 0 * u if straight else 4 * u**2], axis=1)
    R_trk = np.array([random_rotation(rng) for _ in range(n)])
    s, R, t = decompose_similarity(T_trk_from_sfm)
    c_sfm = apply(np.linalg.inv(T_trk_from_sfm), path)
    R_sfm = np.einsum("ij,njk->nik", R.T, R_trk)
    noisy_p = path + rng.normal(size=(n, 3)) * pos_noise / np.sqrt(3)
    noisy_R = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.radians(rot_noise_deg) / np.sqrt(3)).as_matrix() @ R_trk
    return T_trk_from_sfm, c_sfm, R_sfm, noisy_p, noisy_R


@pytest.mark.parametrize("seed", range(5))
def test_scale_and_pose_from_noisy_tracker(seed):
    rng = np.random.default_rng(seed)
    T, c, Rs, p, Rt = _scene(rng)
    fit = fit_tracker_similarity(c, Rs, p, Rt, accuracy_mm=0.5, accuracy_deg=0.5)
    s_true, R_true, _ = decompose_similarity(T)
    s, R, _ = decompose_similarity(fit.T_tracker_from_sfm)
    assert abs(s / s_true - 1) < 0.01
    assert rotation_angle_deg(R.T @ R_true) < 0.3
    assert fit.inliers.mean() > 0.95
    assert 0.3 < fit.rms_mm < 0.7  # the stated 0.5 mm RMS comes back as the residual
    assert 0 < fit.scale_std_rel < 0.005


def test_bad_poses_are_outliers_not_averaged_in():
    rng = np.random.default_rng(7)
    T, c, Rs, p, Rt = _scene(rng)
    bad = [3, 17, 30, 41]
    p[bad] += rng.normal(size=(4, 3)) * 15.0  # e.g. metal near the field generator
    fit = fit_tracker_similarity(c, Rs, p, Rt, accuracy_mm=0.5, accuracy_deg=0.5)
    assert set(np.flatnonzero(~fit.inliers)) >= set(bad)
    assert abs(fit.scale / decompose_similarity(T)[0] - 1) < 0.01
    plain = decompose_similarity(umeyama(c, p))[0] / decompose_similarity(T)[0] - 1
    assert abs(plain) > abs(fit.scale / decompose_similarity(T)[0] - 1)  # the plain fit is pulled off


def test_straight_path_rotation_fixed_by_orientations():
    """Collinear centres fix no roll about the path; the tracked orientations do."""
    rng = np.random.default_rng(3)
    T, c, Rs, p, Rt = _scene(rng, straight=True)
    fit = fit_tracker_similarity(c, Rs, p, Rt, accuracy_mm=0.5, accuracy_deg=0.5)
    _, R_true, _ = decompose_similarity(T)
    assert rotation_angle_deg(decompose_similarity(fit.T_tracker_from_sfm)[1].T @ R_true) < 0.3
    assert abs(fit.scale / decompose_similarity(T)[0] - 1) < 0.01


def test_wrong_hand_eye_shows_in_the_residuals():
    rng = np.random.default_rng(4)
    T, c, Rs, p, Rt = _scene(rng)
    E = Rotation.from_euler("y", 20, degrees=True).as_matrix()  # hand-eye rotation off by 20 deg
    fit = fit_tracker_similarity(c, Rs, p, Rt @ E, accuracy_mm=0.5, accuracy_deg=0.5)
    good = fit_tracker_similarity(c, Rs, p, Rt, accuracy_mm=0.5, accuracy_deg=0.5)
    assert fit.median_rotation_deg > 5 * good.median_rotation_deg


def test_degenerate_inputs_raise():
    with pytest.raises(ValueError, match="at least 3"):
        fit_tracker_similarity(np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)),
                               np.tile(np.eye(3), (2, 1, 1)), accuracy_mm=0.5, accuracy_deg=0.5)
    with pytest.raises(ValueError, match="do not move"):
        fit_tracker_similarity(np.zeros((5, 3)), np.tile(np.eye(3), (5, 1, 1)), np.ones((5, 3)),
                               np.tile(np.eye(3), (5, 1, 1)), accuracy_mm=0.5, accuracy_deg=0.5)
