"""Closest points on triangle meshes and point clouds (C++17 core, threaded, GIL released).

>>> from pipeline.spatial import CovarianceTree
>>> tree = CovarianceTree(vertices, faces)
>>> res = tree.closest_points(points)                       # cold
>>> res = tree.closest_points(moved, hint_faces=res.faces)  # warm re-query

See ``.notes/spatial.md`` for the strategies, the API and the benchmark.
"""

from ._api import (
    STRATEGIES,
    BoundingSphereSearch,
    ClosestPointResult,
    CovarianceTree,
    KDTree,
    LinearSearch,
    Octree,
)
from .bruteforce import closest_points_bruteforce

__all__ = [
    "ClosestPointResult",
    "LinearSearch",
    "BoundingSphereSearch",
    "Octree",
    "KDTree",
    "CovarianceTree",
    "STRATEGIES",
    "closest_points_bruteforce",
]
