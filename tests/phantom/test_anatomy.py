"""Procedural and loaded airways: orientation, centreline, resolution, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.errors import InputError
from pipeline.phantom.anatomy import boundary_loops, cap_open_ends, load_airway_mesh, make_airway
from pipeline.phantom.config import AirwayConfig

from .conftest import ray_hits, real_airway_paths


def _rays_from_centreline(aw, n_rays=6, seed=0, every=10):
    rng = np.random.default_rng(seed)
    o = np.repeat(aw.centerline_mm[::every], n_rays, axis=0)
    d = rng.normal(size=o.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def _assert_normals_into_lumen(aw, ends_mm=5.0):
    """Rays cast from the centreline (away from the open ends) hit faces that face them."""
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(aw.centerline_mm, axis=0), axis=1))])
    keep = (s > ends_mm) & (s < s[-1] - ends_mm)
    sub = type(aw)(aw.vertices_mm, aw.faces, aw.centerline_mm[keep], aw.radius_mm[keep])
    o, d = _rays_from_centreline(sub)
    t, fid = ray_hits(aw.vertices_mm, aw.faces, o, d)
    hit = fid >= 0
    assert hit.mean() > 0.9
    facing = np.einsum("ij,ij->i", aw.face_normals[fid[hit]], d[hit])
    assert (facing < 0).all(), f"{(facing >= 0).sum()} faces seen from inside point out of the lumen"


def test_procedural_tube_orientation_resolution_and_centreline(small_airway):
    aw = small_airway
    assert aw.vertices_mm.dtype == np.float64 and aw.faces.dtype == np.int64
    m = trimesh.Trimesh(aw.vertices_mm, aw.faces, process=False)
    assert m.is_winding_consistent
    assert abs(len(aw.faces) - 20_000) < 0.1 * 20_000
    _assert_normals_into_lumen(aw)
    # two open ends (entry at the origin, the deep end far from it)
    loops = boundary_loops(aw.faces)
    assert len(loops) == 2
    assert np.linalg.norm(aw.centerline_mm[0]) < 1e-9
    assert np.linalg.norm(aw.centerline_mm[-1]) > 50.0
    steps = np.linalg.norm(np.diff(aw.centerline_mm, axis=0), axis=1)
    assert np.allclose(steps, 0.5, rtol=0.05)
    # inscribed radius: brute force over all vertices (vertices lie on the wall)
    brute = np.min(np.linalg.norm(aw.centerline_mm[::20, None] - aw.vertices_mm[None], axis=2), axis=1)
    assert np.all(aw.radius_mm[::20] <= brute + 1e-6)
    assert np.all(aw.radius_mm[::20] > brute - 0.1)
    cfg = AirwayConfig()
    assert 0.5 * cfg.deep_radius_mm < aw.radius_mm.min() and aw.radius_mm.max() < 1.5 * cfg.entry_radius_mm


def test_triangle_count_follows_the_option():
    big = make_airway(AirwayConfig(target_triangles=300_000), seed=1)
    assert abs(len(big.faces) - 300_000) < 30_000


def test_deterministic_for_a_seed(small_airway):
    from .conftest import small_config

    again = make_airway(small_config().airway, seed=3)
    assert np.array_equal(again.vertices_mm, small_airway.vertices_mm)
    assert np.array_equal(again.faces, small_airway.faces)
    other = make_airway(small_config().airway, seed=4)
    assert not np.allclose(other.vertices_mm[: len(again.vertices_mm)], again.vertices_mm[: len(other.vertices_mm)])


def test_bifurcation_is_one_open_surface_with_three_ends():
    aw = make_airway(AirwayConfig(bifurcation=True, target_triangles=30_000, length_mm=90.0), seed=2)
    m = trimesh.Trimesh(aw.vertices_mm, aw.faces, process=False)
    assert m.is_winding_consistent
    assert len(m.split(only_watertight=False)) == 1
    assert len(boundary_loops(aw.faces)) == 3
    assert abs(len(aw.faces) - 30_000) < 0.35 * 30_000
    _assert_normals_into_lumen(aw, ends_mm=6.0)


def test_capping_closes_the_tube_consistently(small_airway):
    v, f, n = cap_open_ends(small_airway.vertices_mm, small_airway.faces)
    m = trimesh.Trimesh(v, f, process=False)
    assert n == 2 and m.is_watertight and m.is_winding_consistent
    assert m.volume < 0  # normals point inwards, so the signed volume is negative


def test_loaded_mesh_recovers_the_generator_centreline(small_airway, tmp_path):
    """Oracle: the procedural tube's own centreline; the loader only sees the PLY (in cm)."""
    path = small_airway.save_ply(tmp_path / "tube.ply")
    m = trimesh.load(path, process=False)
    m.vertices = m.vertices / 10.0  # store in cm
    m.faces = m.faces[:, [0, 2, 1]]  # and flipped: the loader must orient it
    m.export(tmp_path / "tube_cm.ply")
    aw = load_airway_mesh([tmp_path / "tube_cm.ply"], "cm")
    assert np.allclose(aw.vertices_mm.min(0), small_airway.vertices_mm.min(0), atol=1e-3)
    _assert_normals_into_lumen(aw)
    # away from the ends, every computed point is within 1 mm of the true centreline
    from scipy.spatial import cKDTree

    d, _ = cKDTree(small_airway.centerline_mm).query(aw.centerline_mm[20:-20])
    assert d.max() < 1.0, d.max()
    assert aw.centerline_length_mm > 0.8 * small_airway.centerline_length_mm


def test_real_airway_mesh(real_airway):
    aw = real_airway
    assert 180.0 < aw.centerline_length_mm < 215.0
    m = trimesh.Trimesh(aw.vertices_mm, aw.faces, process=False)
    assert m.is_winding_consistent and len(m.split(only_watertight=False)) == 1  # patches merged
    _assert_normals_into_lumen(aw, ends_mm=10.0)
    # the entry is at the pharynx (first file): the pharynx patch is nearer the first point
    ph_v = load_airway_mesh(real_airway_paths()[:1], "cm").vertices_mm
    assert np.linalg.norm(aw.centerline_mm[0] - ph_v.mean(0)) < np.linalg.norm(aw.centerline_mm[-1] - ph_v.mean(0))
    # centreline inside the lumen: the nearest wall point is never farther than a ray hit
    o, d = _rays_from_centreline(aw, every=20)
    t, _ = ray_hits(aw.vertices_mm, aw.faces, o, d)
    r = np.repeat(aw.radius_mm[::20], 6)
    assert np.all(r <= t + 1e-6)


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_airway_mesh([tmp_path / "missing.stl"], "mm")
    (tmp_path / "bad.stl").write_text("not a mesh")
    with pytest.raises(InputError):
        load_airway_mesh([tmp_path / "bad.stl"], "mm")
    with pytest.raises(InputError, match="units"):
        load_airway_mesh([tmp_path / "bad.stl"], "inch")
