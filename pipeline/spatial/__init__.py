"""Closest points on triangle meshes and point clouds (C++17 core, threaded, GIL released).

>>> from pipeline.spatial import CovarianceTree
>>> tree = CovarianceTree(vertices, faces)
>>> res = tree.closest_points(points)                       # cold
>>> res = tree.closest_points(moved, hint_faces=res.faces)  # warm re-query

See the README section *Closest points* for the strategies, the API and the benchmark.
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

from ._api import __all__ as _api_all

__all__ = [*_api_all, "closest_points_bruteforce"]
