"""Error maps: signed cloud-to-CT distances and CT coverage by the reconstruction.

Sign convention: the CT mesh's vertex normals point into the lumen (the air). A point's signed
distance is ``+|p - c|`` when ``p`` lies on the lumen side of the CT wall at its closest point ``c``
(``dot(p - c, n(c)) >= 0``, ``n(c)`` the barycentric interpolation of the vertex normals), and
``-|p - c|`` when it lies behind the wall, inside the tissue.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import InputError
from pipeline.mesh_utils import vertex_normals
from pipeline.spatial import CovarianceTree

SIGN_CONVENTION = (
    "signed_distance_mm > 0: the point lies on the lumen (air) side of the CT wall; < 0: behind the wall, "
    "in the tissue. Sign of dot(p - c, n(c)), c = closest CT point, n(c) = barycentric interpolation of the CT "
    "vertex normals (oriented into the lumen) at c."
)


@dataclass
class ErrorMap:
    """Per-point and per-CT-vertex distances, all in CT millimetres.

    Shapes: ``N`` reconstruction points, ``M`` CT vertices.
    """

    signed_distance_mm: np.ndarray
    """(N,) signed distance of each point to the CT mesh (see :data:`SIGN_CONVENTION`)."""
    closest_points_mm: np.ndarray
    """(N, 3) closest point on the CT mesh of each point."""
    closest_faces: np.ndarray
    """(N,) int64 index of the CT triangle holding the closest point."""
    coverage_distance_mm: np.ndarray
    """(M,) distance of each CT vertex to the nearest reconstruction point, capped at ``max_distance_mm``."""
    max_distance_mm: float
    """The cap of ``coverage_distance_mm``."""

    @property
    def distance_mm(self) -> np.ndarray:
        """(N,) unsigned distance."""
        return np.abs(self.signed_distance_mm)


def _check(name: str, a: np.ndarray, cols: int = 3, dtype=np.float64) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype)
    if a.ndim != 2 or a.shape[1] != cols:
        raise InputError(f"{name} must have shape (n, {cols}), got {a.shape}")
    if dtype == np.float64 and not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or infinite values")
    return a


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals from the winding (right hand); zero for degenerate triangles."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) area attributed to each vertex: a third of each adjacent triangle's area."""
    tri = vertices[faces]
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = np.zeros(len(vertices))
    for k in range(3):
        np.add.at(out, faces[:, k], a / 3.0)
    return out


def signed_distances(
    points_mm: np.ndarray, ct_vertices_mm: np.ndarray, ct_faces: np.ndarray, ct_normals: np.ndarray, tree=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance, closest point and closest face of each point (see :data:`SIGN_CONVENTION`)."""
    if len(points_mm) == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64)
    if tree is None:
        tree = CovarianceTree(ct_vertices_mm, ct_faces)
    res = tree.closest_points(points_mm)
    faces_idx = np.asarray(res.faces, np.int64)
    closest = np.asarray(res.points, np.float64).reshape(-1, 3)
    dist = np.asarray(res.distances, np.float64)
    bary = np.asarray(res.barycentric, np.float64).reshape(-1, 3)
    n = np.einsum("nk,nkd->nd", bary, ct_normals[ct_faces[faces_idx]])
    # where the interpolated normal vanishes (opposite vertex normals), fall back to the face normal
    fn = face_normals(ct_vertices_mm, ct_faces[faces_idx])
    weak = np.linalg.norm(n, axis=1) < 1e-9
    if np.any(weak):
        orient = np.sign(np.einsum("nkd,nd->n", ct_normals[ct_faces[faces_idx]], fn))
        n[weak] = fn[weak] * np.where(orient[weak] < 0, -1.0, 1.0)[:, None]
    side = np.einsum("nd,nd->n", points_mm - closest, n)
    return np.where(side < 0, -dist, dist), closest, faces_idx


def coverage_distances(points_mm: np.ndarray, ct_vertices_mm: np.ndarray, max_distance_mm: float) -> np.ndarray:
    """(M,) distance of each CT vertex to the nearest point, capped at ``max_distance_mm``."""
    if len(points_mm) == 0:
        return np.full(len(ct_vertices_mm), float(max_distance_mm))
    tree = CovarianceTree.from_points(points_mm)
    res = tree.closest_points(ct_vertices_mm, max_distance=max_distance_mm)
    d = np.asarray(res.distances, np.float64)
    d = np.where(np.asarray(res.faces) < 0, max_distance_mm, d)
    return np.minimum(np.nan_to_num(d, nan=max_distance_mm, posinf=max_distance_mm), max_distance_mm)


def errormap(
    points_ct_mm: np.ndarray,
    ct_vertices_mm: np.ndarray,
    ct_faces: np.ndarray,
    ct_normals: np.ndarray | None,
    max_distance_mm: float,
) -> ErrorMap:
    """Signed distance of every point to the CT mesh and the coverage of every CT vertex.

    Args:
        points_ct_mm: ``(N, 3)`` reconstruction points already in the CT frame (mm).
        ct_vertices_mm: ``(M, 3)`` CT mesh vertices (mm).
        ct_faces: ``(F, 3)`` CT triangles.
        ct_normals: ``(M, 3)`` CT vertex normals oriented into the lumen; None derives them from
            the winding (then the sign is only right if the winding faces the lumen).
        max_distance_mm: cap of the coverage distances.

    Returns:
        :class:`ErrorMap`.

    Example:
        >>> em = errormap(cloud_mm, V, F, N, max_distance_mm=5.0)
        >>> float(np.sqrt(np.mean(em.signed_distance_mm ** 2)))  # RMS error, mm
    """
    if not max_distance_mm > 0:
        raise InputError(f"max_distance_mm must be > 0, got {max_distance_mm}")
    points = _check("points_ct_mm", points_ct_mm)
    verts = _check("ct_vertices_mm", ct_vertices_mm)
    faces = _check("ct_faces", ct_faces, dtype=np.int64)
    if len(verts) == 0 or len(faces) == 0:
        raise InputError("the CT mesh has no triangles")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise InputError("ct_faces index vertices out of range")
    normals = vertex_normals(verts, faces) if ct_normals is None else _check("ct_normals", ct_normals)
    if len(normals) != len(verts):
        raise InputError(f"ct_normals has {len(normals)} rows for {len(verts)} vertices")
    signed, closest, fidx = signed_distances(points, verts, faces, normals)
    cov = coverage_distances(points, verts, float(max_distance_mm))
    return ErrorMap(
        signed_distance_mm=signed,
        closest_points_mm=closest,
        closest_faces=fidx,
        coverage_distance_mm=cov,
        max_distance_mm=float(max_distance_mm),
    )
