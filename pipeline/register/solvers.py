"""Closed-form and linearised similarity solvers for one ICP step (``RegisterMatches``).

A similarity is a 4x4 matrix ``T = [[s R, t], [0, 1]]`` mapping cloud points into CT mm.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry import apply, decompose_similarity, invert, make_similarity, rotation_angle_deg, umeyama


# The transform helpers live in pipeline.geometry; re-exported here for the ICP code.
invert_similarity = invert


def rodrigues(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``omega`` (radians)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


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
