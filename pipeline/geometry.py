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
    """Split ``T`` into ``(scale, rotation (3,3), translation (3,))``; scale = cube root of det.

    The rotation is re-orthonormalised (nearest rotation by SVD); a non-proper matrix raises.
    """
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    det = np.linalg.det(A)
    if not np.isfinite(det) or det <= 0:
        raise ValueError("not a proper similarity (determinant <= 0)")
    s = det ** (1.0 / 3.0)
    U, _, Vt = np.linalg.svd(A / s)
    R = U @ Vt
    return float(s), R, np.asarray(T, dtype=np.float64)[:3, 3].copy()


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a similarity (or rigid) 4x4 transform."""
    s, R, t = decompose_similarity(T)
    return make_similarity(1.0 / s, R.T, -(R.T @ t) / s)


def umeyama(
    source: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    with_scale: bool = True,
    fixed_scale: float = 1.0,
) -> np.ndarray:
    """Weighted least-squares similarity ``T`` minimising ``sum w |s R p + t - q|^2`` (Umeyama 1991).

    Args:
        source: (N,3) points ``p``.
        target: (N,3) corresponding points ``q``.
        weights: (N,) non-negative weights (None = all 1).
        with_scale: estimate ``s``; otherwise use ``fixed_scale``.

    Returns:
        4x4 similarity. Raises ``ValueError`` on fewer than 3 weighted points or a degenerate
        (collinear) configuration.
    """
    p = np.asarray(source, dtype=np.float64)
    q = np.asarray(target, dtype=np.float64)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    wsum = w.sum()
    if len(p) < 3 or wsum <= 0:
        raise ValueError("need at least 3 weighted correspondences")
    w = w / wsum
    mp = w @ p
    mq = w @ q
    pc = p - mp
    qc = q - mq
    cov = (qc * w[:, None]).T @ pc
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_p = float(w @ np.einsum("ij,ij->i", pc, pc))
    if var_p <= 0 or S[1] <= 1e-12 * max(S[0], 1e-300):
        raise ValueError("degenerate correspondences (points coincide or are collinear)")
    s = float(np.sum(S * np.diag(D)) / var_p) if with_scale else fixed_scale
    t = mq - s * R @ mp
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
