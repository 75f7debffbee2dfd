"""Python API over the C++ closest-point core (``pipeline.spatial._core``).

Five strategies share one interface so that they can be compared on the same data:
:class:`LinearSearch`, :class:`BoundingSphereSearch`, :class:`Octree`, :class:`KDTree` and
:class:`CovarianceTree` (the principal-direction tree, the one to use). Each is built from a
triangle mesh (or, with ``from_points``, from a point cloud) and answers
:meth:`closest_points`.

Copies: ``vertices``/``faces``/``points`` are converted to C-contiguous float64 / int64 only when
they are not already (a copy then); the build copies the triangles into its own reordered
storage, so the caller's arrays may change afterwards. Queries read the points in place (a copy
only when dtype or layout differ) and return fresh arrays.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar, Optional

import numpy as np

from . import _core

__all__ = [
    "ClosestPointResult",
    "LinearSearch",
    "BoundingSphereSearch",
    "Octree",
    "KDTree",
    "CovarianceTree",
    "STRATEGIES",
]


@dataclass(frozen=True)
class ClosestPointResult:
    """Closest points of a batch of queries.

    Attributes:
        points: (N, 3) float64 closest point on the surface (NaN where nothing was found).
        distances: (N,) float64 unsigned Euclidean distance, in the units of the input
            (``inf`` where nothing lies within ``max_distance``).
        faces: (N,) int64 index of the closest face (for ``from_points`` structures: of the
            nearest point); -1 where nothing lies within ``max_distance``.
        barycentric: (N, 3) float64 weights of the face's three corners (``(1, 0, 0)`` for point
            clouds; NaN where nothing was found).
    """

    points: np.ndarray
    distances: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray

    def __len__(self) -> int:
        return int(self.distances.shape[0])

    @property
    def found(self) -> np.ndarray:
        """(N,) bool: a closest point within ``max_distance`` exists."""
        return self.faces >= 0


_MAX_COORD = 1e150


def _as_xyz(array, name: str, *, allow_empty: bool) -> np.ndarray:
    """Validate an (N, 3) array of finite reals; return it as C-contiguous float64."""
    a = np.asarray(array)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if a.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty")
    a = np.ascontiguousarray(a, dtype=np.float64)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{name} contain {int(bad.sum())} non-finite row(s), the first at index {int(np.flatnonzero(bad)[0])}"
        )
    if a.size and np.abs(a).max() > _MAX_COORD:
        raise ValueError(f"{name} contain coordinates beyond {_MAX_COORD:g} (squared distances would overflow)")
    return a


def _as_faces(faces, n_vertices: int) -> np.ndarray:
    f = np.asarray(faces)
    if not np.issubdtype(f.dtype, np.integer) or f.dtype == np.bool_:
        raise ValueError(f"faces must be an integer array, got dtype {f.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise ValueError("faces is empty: the mesh has no triangles")
    if f.dtype == np.uint64 and f.size and int(f.max()) > np.iinfo(np.int64).max:
        raise ValueError(f"faces index vertices out of range [0, {n_vertices})")
    f = np.ascontiguousarray(f, dtype=np.int64)
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= n_vertices:
        raise ValueError(
            f"faces index vertices out of range [0, {n_vertices}): found {lo if lo < 0 else hi}"
        )
    return f


def _threads(threads: Optional[int]) -> int:
    if threads is None:
        return 0
    if isinstance(threads, (bool, np.bool_)) or not isinstance(threads, (int, np.integer)):
        raise ValueError(f"threads must be None or a positive integer, got {threads!r}")
    if threads < 1:
        raise ValueError(f"threads must be None or a positive integer, got {threads}")
    return int(threads)


class _SpatialIndex:
    """Common interface of the five strategies (see the module docstring)."""

    _kind: ClassVar[str] = ""
    #: default ``leaf_size`` of the strategy (measured; see the README, Closest points)
    default_leaf_size: ClassVar[int] = 8

    def __init__(
        self,
        vertices,
        faces,
        *,
        leaf_size: Optional[int] = None,
        min_diag: float = 0.0,
        threads: Optional[int] = None,
    ):
        """Build over a triangle mesh.

        Args:
            vertices: (V, 3) real coordinates (any unit; results are in the same unit).
            faces: (F, 3) integer vertex indices.
            leaf_size: trees only: a node with at most this many triangles is a leaf (None:
                the strategy's ``default_leaf_size``, 8; 12 for the CovarianceTree).
            min_diag: trees only: a node whose box diagonal is at most this is a leaf (0: off).
            threads: build threads (None: all cores).

        Raises:
            ValueError: wrong shapes or dtypes, non-finite coordinates, faces out of range,
                an empty mesh.
        """
        v = _as_xyz(vertices, "vertices", allow_empty=False)
        f = _as_faces(faces, v.shape[0])
        self._init_core(lambda: _core.build_mesh(self._kind, v, f, *self._opts(leaf_size, min_diag, threads)))
        self._from_points = False

    @classmethod
    def from_points(
        cls,
        points,
        *,
        leaf_size: Optional[int] = None,
        min_diag: float = 0.0,
        threads: Optional[int] = None,
    ):
        """Build over a point cloud (N, 3): the things are points and ``faces`` in a result is
        the index of the nearest point (``barycentric`` is ``(1, 0, 0)``)."""
        p = _as_xyz(points, "points", allow_empty=False)
        self = cls.__new__(cls)
        self._init_core(lambda: _core.build_points(cls._kind, p, *cls._opts(leaf_size, min_diag, threads)))
        self._from_points = True
        return self

    @classmethod
    def _opts(cls, leaf_size, min_diag, threads):
        if leaf_size is None:
            leaf_size = cls.default_leaf_size
        if isinstance(leaf_size, bool) or not isinstance(leaf_size, (int, np.integer)) or leaf_size < 1:
            raise ValueError(f"leaf_size must be a positive integer, got {leaf_size!r}")
        min_diag = float(min_diag)
        if not (min_diag >= 0.0) or not np.isfinite(min_diag):
            raise ValueError(f"min_diag must be a finite value >= 0, got {min_diag!r}")
        return int(leaf_size), min_diag, _threads(threads)

    def _init_core(self, build) -> None:
        t0 = time.perf_counter()
        self._core = build()
        self.build_seconds: float = time.perf_counter() - t0
        """Wall time of the build, seconds."""

    @property
    def n_faces(self) -> int:
        """Number of things: faces (or points for ``from_points``)."""
        return int(self._core.size)

    @property
    def nbytes(self) -> int:
        """Bytes held by the structure (triangle copies, index maps, nodes)."""
        return int(self._core.nbytes)

    @property
    def n_nodes(self) -> int:
        """Tree nodes (0 for the linear strategies)."""
        return int(self._core.n_nodes)

    @property
    def depth(self) -> int:
        """Depth of the deepest leaf (0 for the linear strategies)."""
        return int(self._core.depth)

    def closest_points(
        self,
        points,
        *,
        hint_faces=None,
        max_distance: float = np.inf,
        threads: Optional[int] = None,
    ) -> ClosestPointResult:
        """Closest point on the surface for every query point.

        Args:
            points: (N, 3) real query points (N may be 0).
            hint_faces: (N,) integer faces of a previous answer (-1: no hint), e.g.
                ``previous.faces``. The search starts with the bound the hinted face gives;
                the answer is the same as without hints (up to exact ties), only faster when
                the points moved little.
            max_distance: only look this far (same unit as the mesh); farther queries get
                ``distances = inf``, ``faces = -1``, NaN points.
            threads: query threads (None: all cores); the GIL is released meanwhile.

        Returns:
            ClosestPointResult with points (N, 3), distances (N,), faces (N,) int64 and
            barycentric (N, 3).

        Raises:
            ValueError: wrong shape/dtype, non-finite points, hints of the wrong length or out of
                range, negative or NaN ``max_distance``, bad ``threads``.

        Example:
            >>> tree = CovarianceTree(vertices, faces)
            >>> res = tree.closest_points(points)
            >>> res2 = tree.closest_points(points + 0.1, hint_faces=res.faces)
        """
        p = _as_xyz(points, "points", allow_empty=True)
        hints = None
        if hint_faces is not None:
            h = np.asarray(hint_faces)
            if not np.issubdtype(h.dtype, np.integer) or h.dtype == np.bool_:
                raise ValueError(f"hint_faces must be an integer array, got dtype {h.dtype}")
            if h.shape != (p.shape[0],):
                raise ValueError(f"hint_faces must have shape ({p.shape[0]},), got {h.shape}")
            hints = np.ascontiguousarray(h, dtype=np.int64)
            if hints.size and (hints.min() < -1 or hints.max() >= self.n_faces):
                raise ValueError(f"hint_faces out of range [-1, {self.n_faces})")
        try:
            max_distance = float(max_distance)
        except (TypeError, ValueError):
            raise ValueError(f"max_distance must be a number, got {max_distance!r}") from None
        if not (max_distance >= 0.0):
            raise ValueError(f"max_distance must be >= 0 (or inf), got {max_distance}")
        pts, dist, faces, bary = self._core.query(p, hints, max_distance, _threads(threads))
        return ClosestPointResult(points=pts, distances=dist, faces=faces, barycentric=bary)

    def __repr__(self) -> str:
        what = "points" if self._from_points else "faces"
        return f"{type(self).__name__}({self.n_faces} {what}, {self.nbytes / 1e6:.1f} MB)"


class LinearSearch(_SpatialIndex):
    """Every triangle in turn, filtered by its bounding box enlarged by the current bound."""

    _kind = "linear"


class BoundingSphereSearch(_SpatialIndex):
    """Every triangle in turn, filtered by its enclosing sphere (seed construction)."""

    _kind = "sphere"


class Octree(_SpatialIndex):
    """Octree of bounded things: axis-aligned boxes over all vertices, split at the box centre
    by the triangles' centroids; nearest octant first."""

    _kind = "octree"


class KDTree(_SpatialIndex):
    """KD tree of bounded things: axis-aligned boxes, median split along the longest axis."""

    _kind = "kdtree"


class CovarianceTree(_SpatialIndex):
    """Covariance (principal-direction) tree.

    Every node has its own frame: origin at the centroid of its triangles' vertices, x along
    the largest eigenvector of their covariance; an oriented box in that frame over all
    vertices; the split is by the sign of the local x of each triangle's centroid (a balanced
    median split when that leaves one side empty). Leaves by count (``leaf_size``) or box
    diagonal (``min_diag``). The search transforms the query into each node frame, prunes by
    the box distance against the current bound and visits the nearer child first.
    """

    _kind = "covtree"
    # 12, not 8: the same query speed (the plane and disc filters make the extra triangle
    # tests cheap), a faster build and less memory
    default_leaf_size = 12


STRATEGIES = {
    "LinearSearch": LinearSearch,
    "BoundingSphereSearch": BoundingSphereSearch,
    "Octree": Octree,
    "KDTree": KDTree,
    "CovarianceTree": CovarianceTree,
}
