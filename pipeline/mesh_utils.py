"""Triangle-mesh helpers shared by the ct and report stages: vertex normals, merging coinciding vertices
and quadric decimation."""

from __future__ import annotations

import numpy as np


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float64 area-weighted unit vertex normals following the face winding (right-hand rule).

    A vertex in no triangle (or only in degenerate ones) gets ``(0, 0, 0)``.
    """
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(vertices, dtype=np.float64)
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)


def merge_coincident_vertices(vertices: np.ndarray, faces: np.ndarray, tolerance: float
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices that fall in one cell of a grid of ``tolerance`` (STL stores each triangle's corners).

    Returns ``(vertices, faces)``: the first vertex of each cell, in the cells' sorted order, and
    the faces re-indexed to them (degenerate faces are kept: the caller decides).
    """
    q = np.round(vertices / tolerance).astype(np.int64)
    _, first, inverse = np.unique(q, axis=0, return_index=True, return_inverse=True)
    return vertices[first], inverse.reshape(-1)[faces]


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int, values: dict[str, np.ndarray] | None = None):
    """Quadric decimation (Open3D) to at most ``max_faces`` triangles; vertex arrays follow the nearest old vertex.

    Args:
        vertices: ``(N, 3)`` positions.
        faces: ``(F, 3)`` triangle indices.
        max_faces: the triangle budget.
        values: per-vertex arrays (``{"cov": (N,) array}``) carried to the new vertices.

    Returns:
        ``(vertices, faces, values)``: float64 ``(N', 3)``, int64 ``(F', 3)`` and the carried
        arrays; the input unchanged when it has at most ``max_faces`` triangles.
    """
    values = values or {}
    if len(faces) <= max_faces:
        return vertices, faces, values
    from scipy.spatial import cKDTree

    from pipeline._o3d import o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                  o3d.utility.Vector3iVector(faces.astype(np.int32)))
    m = m.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
    m.remove_unreferenced_vertices()
    v2 = np.asarray(m.vertices)
    f2 = np.asarray(m.triangles).astype(np.int64)
    if not values:
        return v2, f2, {}
    _, idx = cKDTree(vertices).query(v2)
    return v2, f2, {k: np.asarray(a)[idx] for k, a in values.items()}
