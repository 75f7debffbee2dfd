"""Closed-form and linearised similarity solvers for one ICP step (``RegisterMatches``).

A similarity is a 4x4 matrix ``T = [[s R, t], [0, 1]]`` mapping cloud points into CT mm.
"""

from __future__ import annotations

import numpy as np


def make_similarity(scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 matrix ``[[s R, t], [0, 1]]``."""
    T = np.eye(4)
    T[:3, :3] = scale * np.asarray(rotation, dtype=np.float64)
    T[:3, 3] = translation
    return T


def decompose_similarity(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Split ``T`` into ``(scale, rotation (3,3), translation (3,))``; scale = cube root of det."""
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    det = np.linalg.det(A)
    if not np.isfinite(det) or det <= 0:
        raise ValueError("not a proper similarity (determinant <= 0)")
    s = det ** (1.0 / 3.0)
    U, _, Vt = np.linalg.svd(A / s)
    R = U @ Vt
    return float(s), R, np.asarray(T, dtype=np.float64)[:3, 3].copy()


def invert_similarity(T: np.ndarray) -> np.ndarray:
    """Inverse of a similarity, exact (no general matrix inverse)."""
    s, R, t = decompose_similarity(T)
    return make_similarity(1.0 / s, R.T, -(R.T @ t) / s)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``T`` applied to points (N,3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rodrigues(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``omega`` (radians)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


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


def point_to_plane_step(
    x: np.ndarray,
    q: np.ndarray,
    n: np.ndarray,
    weights: np.ndarray,
    *,
    with_scale: bool = True,
) -> np.ndarray:
    """Linearised similarity update ``dT`` minimising ``sum w (n . (dT x - q))^2``.

    ``x`` are the currently transformed cloud points, ``q`` their closest points, ``n`` the unit
    normals there. The update is ``x -> c + (1 + sigma) Rot(omega) (x - c) + tau`` around the
    weighted centroid ``c``, solved by 7x7 (6x6 rigid) normal equations and re-orthonormalised.
    """
    w = np.asarray(weights, dtype=np.float64)
    c = (w @ x) / w.sum()
    xc = x - c
    r = np.einsum("ij,ij->i", n, x - q)
    cols = [np.cross(xc, n), n]
    if with_scale:
        cols.append(np.einsum("ij,ij->i", n, xc)[:, None])
    J = np.hstack(cols)
    # scale the columns so that the normal equations are well conditioned
    norm = np.sqrt((J * J * w[:, None]).sum(axis=0)) + 1e-300
    Jn = J / norm
    A = (Jn * w[:, None]).T @ Jn
    b = -(Jn * w[:, None]).T @ r
    A += np.eye(A.shape[0]) * 1e-9 * np.trace(A)
    dx = np.linalg.solve(A, b) / norm
    omega, tau = dx[:3], dx[3:6]
    sigma = float(dx[6]) if with_scale else 0.0
    sigma = float(np.clip(sigma, -0.5, 1.0))
    R = rodrigues(omega)
    s = 1.0 + sigma
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = c - s * R @ c + tau
    return T
