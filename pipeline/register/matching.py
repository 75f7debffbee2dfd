"""Correspondences and their weights (cisstICP's ``ComputeMatches`` / ``FilterMatches``).

The tree search itself lives in ``pipeline.spatial``; this module turns its answers into
weighted matches: trimming by quantile (coarse stages) or a robust threshold from the core of
the residual distribution (fine stage).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# quantile of |N(0, 1)| used for the robust sigma of the core residuals (40 % of the matches:
# robust to up to 60 % outliers and partial overlap)
_CORE_QUANTILE = 0.4
_HALF_NORMAL_Q40 = 0.5244005127080407


@dataclass
class Target:
    """A CT mesh prepared for registration: tree, face normals, surface samples."""

    vertices: np.ndarray
    """(V,3) float64 vertices in CT mm."""
    faces: np.ndarray
    """(F,3) int64 triangles."""
    tree: object
    """Closest-point tree (``CovarianceTree``)."""
    face_normals: np.ndarray
    """(F,3) unit face normals (orientation irrelevant to the metrics used)."""
    samples: np.ndarray
    """(S,3) area-uniform surface samples (initialisation statistics)."""

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, tree=None, *, n_samples: int = 20000, seed: int = 0) -> "Target":
        from pipeline.register.tree import build_tree

        V = np.ascontiguousarray(vertices, dtype=np.float64)
        F = np.ascontiguousarray(faces, dtype=np.int64)
        if tree is None:
            tree = build_tree(V, F)
        tri = V[F]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        normals = cross / np.maximum(area2, 1e-300)[:, None]
        rng = np.random.default_rng(seed)
        prob = area2 / area2.sum()
        idx = rng.choice(len(F), size=n_samples, p=prob)
        u, v = rng.random((2, n_samples))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[idx]
        samples = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        return cls(V, F, tree, normals, samples)


@dataclass
class Matches:
    """Closest points of the transformed cloud and their weights."""

    closest: np.ndarray
    """(N,3) closest points on the mesh (CT mm)."""
    distances: np.ndarray
    """(N,) distances (CT mm)."""
    faces: np.ndarray
    """(N,) face of each closest point (the next iteration's hints)."""
    normals: np.ndarray
    """(N,3) unit normals of those faces."""
    weights: np.ndarray
    """(N,) weights in [0, 1] (0 = rejected)."""
    threshold_mm: float
    """Distance below which a match counts as an inlier."""


def compute_matches(target: Target, x: np.ndarray, hints: np.ndarray | None, threads: int | None) -> Matches:
    """Closest points of ``x`` (already in CT mm) with warm-start hints; weights all 1."""
    r = target.tree.closest_points(x, hint_faces=hints, threads=threads or None)
    faces = np.asarray(r.faces, dtype=np.int64)
    return Matches(
        closest=np.asarray(r.points),
        distances=np.asarray(r.distances),
        faces=faces,
        normals=target.face_normals[faces],
        weights=np.ones(len(x)),
        threshold_mm=np.inf,
    )


def robust_sigma(distances: np.ndarray) -> float:
    """Standard deviation of the core residuals, from the 40 % quantile of the distances."""
    return float(np.quantile(distances, _CORE_QUANTILE) / _HALF_NORMAL_Q40)


def filter_trimmed(m: Matches, keep_fraction: float) -> Matches:
    """Keep the ``keep_fraction`` smallest distances (trimmed ICP)."""
    thr = float(np.quantile(m.distances, keep_fraction))
    m.weights = (m.distances <= thr).astype(np.float64)
    m.threshold_mm = thr
    return m


def filter_sigma(m: Matches, k_sigma: float, max_distance_mm: float = 0.0) -> Matches:
    """Keep matches within ``k_sigma`` robust sigmas (and ``max_distance_mm`` when > 0)."""
    thr = k_sigma * robust_sigma(m.distances)
    if max_distance_mm > 0:
        thr = min(thr, max_distance_mm)
    m.weights = (m.distances <= thr).astype(np.float64)
    m.threshold_mm = float(thr)
    return m


def trimmed_rms(distances: np.ndarray, keep_fraction: float) -> float:
    """RMS of the ``keep_fraction`` smallest distances."""
    d = np.sort(distances)[: max(3, int(len(distances) * keep_fraction))]
    return float(np.sqrt(np.mean(d * d)))
