"""Small rigid/similarity transform helpers shared by the stages (4x4 homogeneous, float64).

Naming: ``T_b_from_a`` maps points in frame ``a`` to frame ``b``: ``p_b = T_b_from_a @ p_a``.
A similarity ``T = [[s R, t], [0, 1]]`` carries its scale in the upper-left block.
"""

from __future__ import annotations

import numpy as np


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to ``points (N,3)``."""
    T = np.asarray(T, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def make_similarity(scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix of ``p -> scale * R p + t``."""
    T = np.eye(4)
    T[:3, :3] = scale * np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def decompose_similarity(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R, t) of a similarity 4x4 (scale = cube root of det of the linear block)."""
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    return s, A / s, np.asarray(T, dtype=np.float64)[:3, 3].copy()


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a similarity (or rigid) 4x4 transform."""
    s, R, t = decompose_similarity(T)
    return make_similarity(1.0 / s, R.T, -(R.T @ t) / s)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares similarity ``T_dst_from_src`` (Umeyama 1991), optionally weighted.

    Args:
        src: (N,3) points; dst: (N,3) corresponding points; N >= 3 non-collinear.
        with_scale: estimate the scale (else rigid).
        weights: (N,) non-negative weights.
    Returns:
        4x4 matrix with ``dst ~ T @ src``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two (N,3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = float(w @ np.sum(xs * xs, axis=1))
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return make_similarity(s, R, t)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    c = (np.trace(np.asarray(R)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed rotation matrix (from a random unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
