"""Access to the closest-point engine (``pipeline.spatial.CovarianceTree``).

TEMPORARY: while ``pipeline.spatial`` is being written, :func:`build_tree` falls back to an
adaptor over Open3D's ``RaycastingScene`` with the same interface (``hint_faces`` ignored).
Delete :class:`_Open3DTree` once ``from pipeline.spatial import CovarianceTree`` works.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.log import get_logger

log = get_logger(__name__)


@dataclass
class _Closest:
    points: np.ndarray
    distances: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray


class _Open3DTree:
    """Stand-in for ``CovarianceTree`` over Open3D's BVH (same call signature)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from pipeline._o3d import o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
        )
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces_array = np.asarray(faces, dtype=np.int64)

    def closest_points(self, points, hint_faces=None, max_distance=np.inf, threads=None):
        points = np.ascontiguousarray(points, dtype=np.float64)
        kw = {"nthreads": int(threads)} if threads else {}
        r = self.scene.compute_closest_points(self._o3d.core.Tensor(points.astype(np.float32)), **kw)
        faces = r["primitive_ids"].numpy().astype(np.int64)
        uv = r["primitive_uvs"].numpy().astype(np.float64)
        # exact closest point in float64 from the barycentric coordinates
        tri = self.vertices[self.faces_array[faces]]
        bary = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
        closest = np.einsum("ni,nij->nj", bary, tri)
        dist = np.linalg.norm(closest - points, axis=1)
        return _Closest(closest, dist, faces, bary)


def build_tree(vertices: np.ndarray, faces: np.ndarray):
    """Closest-point tree over a triangle mesh (``CovarianceTree`` when available)."""
    try:
        from pipeline.spatial import CovarianceTree
    except ImportError:
        log.debug("pipeline.spatial.CovarianceTree not available; using the Open3D stand-in")
        return _Open3DTree(vertices, faces)
    return CovarianceTree(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64))
