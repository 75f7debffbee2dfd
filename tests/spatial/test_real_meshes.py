"""The CovarianceTree on the real CT airway (mm) and the bunny: against Open3D's
RaycastingScene and against the float64 brute-force oracle."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.spatial import CovarianceTree, closest_points_bruteforce
from pipeline.spatial.meshes import load_upper_airway_mm
from tests.fixtures.meshes import load_bunny

from .conftest import data_dir_or_skip, queries_around
from .helpers import assert_valid_closest


@pytest.fixture(scope="module")
def airway():
    return load_upper_airway_mm(data_dir_or_skip("upper-airway-pd01"))


def test_airway_is_millimetres(airway):
    v, f = airway
    extent = v.max(0) - v.min(0)
    assert 100 < extent.max() < 300  # the ~19 cm tube
    assert f.shape[0] == 13577 + 20573 + 11491


def test_airway_matches_open3d(airway):
    o3d = pytest.importorskip("pipeline._o3d").o3d
    v, f = airway
    rng = np.random.default_rng(0)
    q = queries_around(rng, v, f, n=5000, spread=0.05)
    # Open3D computes in float32. The CT frame puts the airway ~4.9 m from the origin, where
    # float32 resolves only ~5e-4 mm; so centre it, and give both engines the same
    # float32-representable input: the comparison then measures Open3D's float32 arithmetic.
    centre = v.mean(0)
    v32, q32 = (v - centre).astype(np.float32), (q - centre).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v32), o3d.core.Tensor(f.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor(q32))
    d_o3d = np.linalg.norm(ans["points"].numpy().astype(np.float64) - q32, axis=1)
    res = CovarianceTree(v32.astype(np.float64), f).closest_points(q32.astype(np.float64))
    # float32 arithmetic on ~120 mm coordinates: eps32 * |x| ~ 1.4e-5 mm (measured max 7e-6 mm,
    # median 2e-7 mm)
    tol = np.finfo(np.float32).eps * float(np.abs(v32).max())
    err = np.abs(res.distances - d_o3d)
    assert err.max() < tol
    assert np.median(err) < 1e-6
    # the same closest point (faces may differ at shared vertices and edges: ties), except for
    # rare near-ties between distinct places, where float32 may pick the other one
    gap = np.linalg.norm(ans["points"].numpy().astype(np.float64) - res.points, axis=1)
    assert (gap < 1e-3).mean() > 0.995


def test_airway_matches_float64_bruteforce(airway):
    v, f = airway
    rng = np.random.default_rng(1)
    q = queries_around(rng, v, f, n=150, spread=0.05)
    res = CovarianceTree(v, f).closest_points(q)
    ref = closest_points_bruteforce(v, f, q)
    assert_valid_closest(res, v, f, q, ref.distances)


def test_bunny_matches_float64_bruteforce():
    v, f = load_bunny(data_dir_or_skip("bunny"))
    assert f.shape[0] == 69451
    rng = np.random.default_rng(2)
    q = queries_around(rng, v, f, n=100, spread=0.05)
    res = CovarianceTree(v, f).closest_points(q)
    assert_valid_closest(res, v, f, q, closest_points_bruteforce(v, f, q).distances)
