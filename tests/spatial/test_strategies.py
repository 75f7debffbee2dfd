"""Every strategy equals the brute-force oracle (distances within 1e-9 relative, the same point
up to ties) on awkward meshes and queries; hints and threads never change an answer."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.spatial import STRATEGIES, CovarianceTree, KDTree, closest_points_bruteforce

from .conftest import degenerate_mesh, queries_around, random_soup, small_tube
from .helpers import assert_same_answer, assert_valid_closest


def _mesh_case(name, rng):
    if name == "random_soup":
        v, f = random_soup(rng)
    elif name == "tube":
        v, f = small_tube(3000)
    elif name == "degenerate":
        v, f = degenerate_mesh(rng)
    elif name == "duplicated":
        # every vertex twice (faces mix the copies) and every face twice
        v0, f0 = small_tube(800)
        v = np.concatenate([v0, v0])
        pick = rng.integers(0, 2, f0.shape) * v0.shape[0]
        f = np.concatenate([f0 + pick, f0])
    elif name == "far_from_origin":
        v, f = small_tube(2000)
        v = v + np.array([1e6, -1e6, 1e6])
    elif name == "one_triangle":
        v = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.0], [0.3, 1.1, 0.4]])
        f = np.array([[0, 1, 2]])
    else:
        raise AssertionError(name)
    return v, f


CASES = ["random_soup", "tube", "degenerate", "duplicated", "far_from_origin", "one_triangle"]


def _queries(rng, v, f):
    q = queries_around(rng, v, f, n=150)
    size = float(np.linalg.norm(v.max(0) - v.min(0)))
    centre = v.mean(0)
    k = min(f.shape[0], 20)
    on_vertices = v[f[:k, 0]]
    on_edges = v[f[:k, 1]] + rng.uniform(0, 1, (k, 1)) * (v[f[:k, 2]] - v[f[:k, 1]])
    far = centre + rng.normal(size=(20, 3)) * size * 1e3
    return np.concatenate([q, on_vertices, on_edges, far])


@pytest.mark.parametrize("case", CASES)
def test_equals_bruteforce(strategy, case):
    rng = np.random.default_rng(abs(hash(case)) % 2**32 if False else CASES.index(case))
    v, f = _mesh_case(case, rng)
    q = _queries(rng, v, f)
    ref = closest_points_bruteforce(v, f, q)
    tree = strategy(v, f, leaf_size=4)
    res = tree.closest_points(q)
    assert_valid_closest(res, v, f, q, ref.distances)
    # queries on vertices and edges are on the surface
    n_on = 2 * min(f.shape[0], 20)
    on = slice(300, 300 + n_on)
    assert (res.distances[on] <= 1e-9 * max(1.0, np.abs(v).max())).all()
    assert tree.n_faces == f.shape[0]
    assert tree.nbytes > 0


@pytest.mark.parametrize("case", ["tube", "degenerate", "random_soup"])
def test_hints_never_change_the_answer(strategy, case):
    rng = np.random.default_rng(11)
    v, f = _mesh_case(case, rng)
    q = _queries(rng, v, f)
    tree = strategy(v, f)
    cold = tree.closest_points(q)
    # a small motion re-query with the previous faces as hints
    moved = q + rng.normal(size=q.shape) * 0.01
    cold2 = tree.closest_points(moved)
    warm = tree.closest_points(moved, hint_faces=cold.faces)
    assert_same_answer(cold2, warm, v, f, moved)
    # arbitrary (bad) hints, and "no hint" markers
    hints = rng.integers(-1, f.shape[0], q.shape[0])
    assert_same_answer(cold2, tree.closest_points(moved, hint_faces=hints), v, f, moved)


def test_strategies_agree_with_each_other_on_a_larger_tube():
    rng = np.random.default_rng(3)
    v, f = small_tube(20000)
    q = queries_around(rng, v, f, n=2000)  # >= 512 queries: the Morton-ordered path
    q = np.concatenate([q, q + 0.01])
    ref = CovarianceTree(v, f).closest_points(q)
    sub = rng.choice(len(q), 300, replace=False)
    assert_valid_closest(
        type("R", (), {k: getattr(ref, k)[sub] for k in ("points", "distances", "faces", "barycentric")}),
        v, f, q[sub], closest_points_bruteforce(v, f, q[sub]).distances,
    )
    for name, cls in STRATEGIES.items():
        if name == "LinearSearch":
            continue  # covered by the oracle tests; slow at this size
        assert_same_answer(ref, cls(v, f).closest_points(q), v, f, q)


def test_threads_do_not_change_results():
    rng = np.random.default_rng(4)
    v, f = small_tube(5000)
    q = queries_around(rng, v, f, n=5000)
    tree = CovarianceTree(v, f, threads=2)
    one = tree.closest_points(q, threads=1)
    two = tree.closest_points(q, threads=2)
    for k in ("points", "distances", "faces", "barycentric"):
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k))
    np.testing.assert_array_equal(CovarianceTree(v, f, threads=1).closest_points(q).distances, two.distances)


def test_max_distance(strategy):
    rng = np.random.default_rng(6)
    v, f = small_tube(1500)
    q = queries_around(rng, v, f, n=200)
    tree = strategy(v, f)
    full = tree.closest_points(q)
    limit = float(np.median(full.distances))
    res = tree.closest_points(q, max_distance=limit)
    inside = full.distances <= limit
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(res.distances[inside], full.distances[inside])
    assert np.isinf(res.distances[~inside]).all()
    assert (res.faces[~inside] == -1).all() and (res.faces[inside] >= 0).all()
    assert np.isnan(res.points[~inside]).all() and np.isnan(res.barycentric[~inside]).all()
    np.testing.assert_array_equal(res.found, inside)
    # the boundary is inclusive
    exact = tree.closest_points(q[:1], max_distance=float(full.distances[0]))
    assert exact.faces[0] >= 0
    zero = tree.closest_points(q, max_distance=0.0)
    assert (zero.faces == -1).all()


def test_empty_query_batch(strategy):
    v, f = small_tube(200)
    res = strategy(v, f).closest_points(np.zeros((0, 3)))
    assert res.points.shape == (0, 3) and res.distances.shape == (0,) and res.faces.shape == (0,)
    assert len(res) == 0


def test_inputs_of_other_dtypes_and_layouts():
    v, f = small_tube(500)
    q = np.asfortranarray(queries_around(np.random.default_rng(0), v, f, n=50))
    ref = CovarianceTree(v, f).closest_points(np.ascontiguousarray(q))
    res = CovarianceTree(v.astype(np.float32).astype(np.float64), f.astype(np.int32)).closest_points(q)
    np.testing.assert_allclose(res.distances, ref.distances, atol=1e-5)
    res = CovarianceTree(v, f.astype(np.uint16)).closest_points(q[::1])
    np.testing.assert_array_equal(res.distances, ref.distances)
    tree = KDTree(v.tolist(), f.tolist())
    np.testing.assert_array_equal(tree.closest_points(q.tolist()).distances, ref.distances)


@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_coplanar_sheet_queries_just_above_it(strategy, offset):
    """A flat sheet of slivers and regular triangles with queries barely above it: the plane
    bound cannot reject any triangle there, so the in-plane disc bound (centroid, radius) does
    the pruning; it must never reject the closest one (also far from the origin)."""
    rng = np.random.default_rng(21)
    n = 12
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(n * n)])
    v[:, :2] += rng.uniform(-0.02, 0.02, (n * n, 2))
    quads = np.array([[i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j] for i in range(n - 1) for j in range(n - 1)])
    f = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    # slivers along a diagonal: long needles next to the sheet's triangles
    a, b = v[0], v[-1]
    w = len(v)
    v = np.concatenate([v, [a + [0, 1e-7, 0], b + [0, 1e-7, 0]]])
    f = np.concatenate([f, [[0, w, w + 1], [0, w + 1, n * n - 1]]])
    v = v + offset
    m = 1200  # >= 512: the Morton-ordered path
    q = np.column_stack([rng.uniform(-0.2, 1.2, (m, 2)), rng.choice([0.0, 1e-9, 1e-4, 0.01, 0.3], m)])
    q[:, 2] *= rng.choice([-1.0, 1.0], m)
    q = q + offset
    ref = closest_points_bruteforce(v, f, q)
    tree = strategy(v, f, leaf_size=3)
    res = tree.closest_points(q)
    assert_valid_closest(res, v, f, q, ref.distances)
    assert_same_answer(res, tree.closest_points(q, hint_faces=np.roll(res.faces, 7)), v, f, q)


def test_queries_beyond_float_range(strategy):
    """Queries so far away (1e15..1e150) that float32 box bounds would overflow or lose every
    digit: the CovarianceTree's float layout then visits every box; all strategies stay exact."""
    rng = np.random.default_rng(5)
    v, f = small_tube(2000)
    q = np.concatenate([
        rng.normal(size=(200, 3)) * 1e16,
        [[1e150, 0.0, 0.0], [0.0, -3e100, 1.0], [1e15, 1e15, 1e15]],
        v.mean(0) + rng.normal(size=(600, 3)),  # near ones in the same (Morton-ordered) batch
    ])
    ref = closest_points_bruteforce(v, f, q)
    res = strategy(v, f, leaf_size=4).closest_points(q)
    np.testing.assert_allclose(res.distances, ref.distances, rtol=1e-9, atol=0)
