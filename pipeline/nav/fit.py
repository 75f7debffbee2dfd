"""Robust similarity of SfM cameras to tracked cameras: the metric scale of a reconstruction.

The fit uses the camera centres and the camera orientations together. Orientations matter: on a
straight stretch the centres are nearly collinear and fix no roll about the path, while every
tracked orientation fixes the whole rotation. The cost (weights from the stated accuracies)::

    sum_i w_i ( |s R c_i + t - p_i|^2 / sigma_p^2  +  |R R_sfm_i - R_trk_i|_F^2 / (2 sigma_r^2) )

is minimised by alternating the closed-form rotation (polar factor) and the closed-form scale and
translation; samples whose position or angle residual exceeds ``k`` robust RMS (never less than
the stated accuracy) get weight 0, and the fit is repeated until the inlier set is stable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import make_similarity, rotation_angle_deg


def _polar(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.eye(3)
    if np.linalg.det(U @ Vt) < 0:
        D[2, 2] = -1
    return U @ D @ Vt


@dataclass
class SimilarityFit:
    """Result of :func:`fit_tracker_similarity`."""

    T_tracker_from_sfm: np.ndarray
    """4x4 similarity mapping SfM (= cloud) coordinates to tracker mm."""
    scale: float
    """mm per SfM unit."""
    scale_std_rel: float
    """Standard deviation of the scale relative to it, from the inlier residuals (1 sigma)."""
    inliers: np.ndarray
    """(M,) bool."""
    position_residual_mm: np.ndarray
    """(M,) |s R c + t - p| of every sample, mm."""
    rotation_residual_deg: np.ndarray
    """(M,) angle of R R_sfm_i vs R_trk_i, degrees."""
    iterations: int = 0
    history: list[int] = field(default_factory=list)

    @property
    def rms_mm(self) -> float:
        r = self.position_residual_mm[self.inliers]
        return float(np.sqrt(np.mean(r**2))) if len(r) else float("nan")

    @property
    def median_rotation_deg(self) -> float:
        r = self.rotation_residual_deg[self.inliers]
        return float(np.median(r)) if len(r) else float("nan")


def _solve(c, p, Rs, Rt, w, sigma_p, sigma_r, R0=None):
    """Weighted joint fit; returns (s, R, t)."""
    wn = w / w.sum()
    mc, mp = wn @ c, wn @ p
    cc, pc = c - mc, p - mp
    A = (pc * w[:, None]).T @ cc  # sum w p' c'^T
    # B = sum w R_trk_i R_sfm_i^T: the rotation each sample alone implies
    B = np.einsum("n,nij,nkj->ik", w, Rt, Rs)
    var_c = float(w @ np.einsum("ij,ij->i", cc, cc))
    R = _polar(A) if R0 is None else R0
    s = 1.0
    for _ in range(20):
        s = max(float(np.trace(R.T @ A)) / max(var_c, 1e-300), 1e-12)
        R_new = _polar(2 * s * A / sigma_p**2 + B / sigma_r**2)
        done = np.allclose(R_new, R, atol=1e-12)
        R = R_new
        if done:
            break
    s = max(float(np.trace(R.T @ A)) / max(var_c, 1e-300), 1e-12)
    t = mp - s * R @ mc
    return s, R, t


def fit_tracker_similarity(
    centres_sfm: np.ndarray,
    R_world_from_cam_sfm: np.ndarray,
    centres_trk_mm: np.ndarray,
    R_tracker_from_cam: np.ndarray,
    *,
    accuracy_mm: float,
    accuracy_deg: float,
    outlier_k: float = 4.0,
    max_rounds: int = 10,
) -> SimilarityFit:
    """Fit ``T_tracker_from_sfm`` (similarity) to paired cameras, robust to a few bad poses.

    Args:
        centres_sfm: (M,3) SfM camera centres (arbitrary units).
        R_world_from_cam_sfm: (M,3,3) SfM camera orientations (camera axes in the SfM frame).
        centres_trk_mm: (M,3) tracked camera centres, mm.
        R_tracker_from_cam: (M,3,3) tracked camera orientations.
        accuracy_mm, accuracy_deg: stated RMS accuracy of the tracked cameras (weights; outlier floor).
        outlier_k: outlier threshold in robust RMS.

    Raises:
        ValueError: fewer than 3 samples, or all of them at one place.
    """
    c = np.asarray(centres_sfm, np.float64)
    p = np.asarray(centres_trk_mm, np.float64)
    Rs = np.asarray(R_world_from_cam_sfm, np.float64)
    Rt = np.asarray(R_tracker_from_cam, np.float64)
    m = len(c)
    if m < 3:
        raise ValueError(f"need at least 3 keyframes with a tracker pose, got {m}")
    if np.max(np.linalg.norm(c - c.mean(0), axis=1)) <= 0 or np.max(np.linalg.norm(p - p.mean(0), axis=1)) <= 0:
        raise ValueError("the cameras do not move: the scale is undefined")
    sigma_p = float(accuracy_mm)
    sigma_r = float(np.radians(accuracy_deg))
    inl = np.ones(m, bool)
    history = []
    R = None
    for it in range(1, max_rounds + 1):
        s, R, t = _solve(c[inl], p[inl], Rs[inl], Rt[inl], np.ones(int(inl.sum())), sigma_p, sigma_r, None)
        res_p = np.linalg.norm(s * c @ R.T + t - p, axis=1)
        res_r = np.array([rotation_angle_deg(R @ a @ b.T) for a, b in zip(Rs, Rt)])
        # robust RMS of the current inliers (median of a 3-D Gaussian norm is ~0.89 of its RMS)
        rms_p = max(float(np.median(res_p[inl])) / 0.89, sigma_p)
        rms_r = max(float(np.median(res_r[inl])) / 0.89, accuracy_deg)
        new = (res_p <= outlier_k * rms_p) & (res_r <= outlier_k * rms_r)
        history.append(int(new.sum()))
        if new.sum() < 3:
            break
        if np.array_equal(new, inl):
            break
        inl = new
    # scale uncertainty: position noise along the spread of the centres (Umeyama's scale variance)
    ci = c[inl] - c[inl].mean(0)
    spread_mm = s * float(np.sqrt(np.mean(np.sum(ci**2, axis=1))))
    rms_in = float(np.sqrt(np.mean(res_p[inl] ** 2))) if inl.any() else float("nan")
    # only the residual component along the spread moves the scale: a third of the 3-D variance
    scale_std_rel = rms_in / np.sqrt(3.0) / max(spread_mm, 1e-12) / np.sqrt(max(int(inl.sum()), 1))
    return SimilarityFit(make_similarity(s, R, t), s, float(scale_std_rel), inl, res_p, res_r, it, history)
