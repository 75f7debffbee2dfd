"""Bad input gives a ValueError that says what is wrong, never a crash."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.spatial import CovarianceTree

from .conftest import small_tube

V, F = small_tube(300)


@pytest.mark.parametrize(
    "vertices, faces, match",
    [
        (V[:, :2], F, r"vertices must have shape \(N, 3\)"),
        (V.ravel(), F, r"vertices must have shape"),
        (np.where(np.arange(V.shape[0])[:, None] == 7, np.nan, V), F, r"vertices contain 1 non-finite row\(s\), the first at index 7"),
        (np.where(np.arange(V.shape[0])[:, None] == 3, np.inf, V), F, "non-finite"),
        (V.astype(complex), F, "real numeric"),
        (V * 1e160, F, "coordinates beyond"),
        (np.array([["a", "b", "c"]]), F[:1] * 0, "real numeric"),
        (np.zeros((0, 3)), np.zeros((0, 3), int), "vertices is empty"),
        (V, np.zeros((0, 3), int), "faces is empty"),
        (V, F[:, :2], r"faces must have shape \(F, 3\)"),
        (V, F.astype(float), "faces must be an integer array"),
        (V, F.astype(bool), "faces must be an integer array"),
        (V, F + V.shape[0], r"out of range \[0, %d\)" % V.shape[0]),
        (V, F - F.max() - 1, "out of range"),
    ],
)
def test_bad_meshes(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        CovarianceTree(vertices, faces)


@pytest.mark.parametrize(
    "points, kwargs, match",
    [
        (np.zeros((4, 2)), {}, r"points must have shape \(N, 3\)"),
        (np.array([[0.0, np.nan, 0.0]]), {}, "non-finite"),
        (np.zeros((4, 3)), {"hint_faces": np.zeros(3, int)}, r"hint_faces must have shape \(4,\)"),
        (np.zeros((4, 3)), {"hint_faces": np.zeros(4)}, "hint_faces must be an integer array"),
        (np.zeros((4, 3)), {"hint_faces": np.full(4, F.shape[0])}, "hint_faces out of range"),
        (np.zeros((4, 3)), {"hint_faces": np.full(4, -2)}, "hint_faces out of range"),
        (np.zeros((4, 3)), {"max_distance": -1.0}, "max_distance must be >= 0"),
        (np.zeros((4, 3)), {"max_distance": float("nan")}, "max_distance must be >= 0"),
        (np.zeros((4, 3)), {"max_distance": "far"}, "max_distance must be a number"),
        (np.zeros((4, 3)), {"threads": 0}, "threads must be None or a positive integer"),
        (np.zeros((4, 3)), {"threads": 1.5}, "threads must be None or a positive integer"),
    ],
)
def test_bad_queries(points, kwargs, match):
    tree = CovarianceTree(V, F)
    with pytest.raises(ValueError, match=match):
        tree.closest_points(points, **kwargs)


@pytest.mark.parametrize(
    "points, kwargs, match",
    [
        (np.zeros((0, 3)), {}, "points is empty"),
        (np.full((3, 3), np.inf), {}, "non-finite"),
        (np.ones((3, 3)), {"leaf_size": 0}, "leaf_size must be a positive integer"),
        (np.ones((3, 3)), {"min_diag": -1}, "min_diag must be a finite value >= 0"),
    ],
)
def test_bad_point_clouds(points, kwargs, match):
    with pytest.raises(ValueError, match=match):
        CovarianceTree.from_points(points, **kwargs)


def test_core_checks_its_own_inputs():
    """The C++ boundary validates too (the Python layer is not the only guard)."""
    from pipeline.spatial import _core

    with pytest.raises(ValueError, match="out of range"):
        _core.build_mesh("covtree", V, F + 10**6)
    with pytest.raises(ValueError, match="non-finite"):
        _core.build_mesh("covtree", np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="empty"):
        _core.build_points("kdtree", np.zeros((0, 3)))
    with pytest.raises(ValueError, match="unknown search strategy"):
        _core.build_mesh("nope", V, F)
    tree = _core.build_mesh("covtree", V, F)
    with pytest.raises(ValueError, match="hint_faces out of range"):
        tree.query(np.zeros((2, 3)), np.array([0, 10**9]))
