"""Closest-point queries for the report: the C++ ``pipeline.spatial.CovarianceTree``.

TEMPORARY: until ``pipeline.spatial`` exports ``CovarianceTree`` this module falls back to an
adaptor with the same API over Open3D's ``RaycastingScene`` (point-to-mesh) and SciPy's
``cKDTree`` (point-to-points). Delete :class:`_FallbackTree` once the engine has landed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class _Closest:
    points: np.ndarray
    distances: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray


class _FallbackTree:
    """Same API as ``CovarianceTree`` for the calls the report makes (temporary)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray | None):
        self.vertices = np.ascontiguousarray(vertices, np.float64).reshape(-1, 3)
        self.faces = None if faces is None else np.ascontiguousarray(faces, np.int64).reshape(-1, 3)
        if self.faces is None:
            from scipy.spatial import cKDTree

            self._kd = cKDTree(self.vertices)
        else:
            from pipeline._o3d import o3d

            self._o3d = o3d
            self._scene = o3d.t.geometry.RaycastingScene()
            self._centre = self.vertices.mean(axis=0) if len(self.vertices) else np.zeros(3)
            self._scene.add_triangles(
                o3d.core.Tensor((self.vertices - self._centre).astype(np.float32)), o3d.core.Tensor(self.faces.astype(np.uint32))
            )

    @classmethod
    def from_points(cls, points: np.ndarray) -> "_FallbackTree":
        return cls(points, None)

    def closest_points(self, points, hint_faces=None, max_distance=np.inf, threads=None) -> _Closest:
        q = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
        if self.faces is None:
            d, idx = self._kd.query(q, workers=-1 if threads is None else threads)
            d = np.asarray(d, np.float64)
            idx = np.asarray(idx, np.int64)
            pts = self.vertices[idx]
            bary = np.zeros((len(q), 3))
            bary[:, 0] = 1.0
        else:
            # Open3D works in float32: query relative to the mesh centre to keep precision.
            r = self._scene.compute_closest_points(self._o3d.core.Tensor((q - self._centre).astype(np.float32)))
            idx = r["primitive_ids"].numpy().astype(np.int64)
            tri = self.vertices[self.faces[idx]]
            bary = _barycentric(r["points"].numpy().astype(np.float64) + self._centre, tri)
            pts = np.einsum("nk,nkd->nd", bary, tri)
            d = np.linalg.norm(q - pts, axis=1)
        far = d > max_distance
        idx = idx.copy()
        idx[far] = -1
        return _Closest(points=pts, distances=d, faces=idx, barycentric=bary)


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of points ``p`` (N,3) in triangles ``tri`` (N,3,3), clipped to the triangle."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("nd,nd->n", v0, v0)
    d01 = np.einsum("nd,nd->n", v0, v1)
    d11 = np.einsum("nd,nd->n", v1, v1)
    d20 = np.einsum("nd,nd->n", v2, v0)
    d21 = np.einsum("nd,nd->n", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 0, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack([1.0 - v - w, v, w], axis=1), 0.0, 1.0)
    return bary / bary.sum(axis=1, keepdims=True)


def tree_class():
    """``pipeline.spatial.CovarianceTree`` when built, else the temporary fallback."""
    try:
        from pipeline.spatial import CovarianceTree  # type: ignore[attr-defined]
    except ImportError:
        return _FallbackTree
    return CovarianceTree
