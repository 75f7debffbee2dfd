"""The procedural nasal cavity: closed, turbinates with meatus >= 3 mm, a flyable camera path,
and a CT volume whose -400 HU iso-surface is the wall."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def nasal_cfg():
    from pipeline.phantom.config import NasalConfig

    return NasalConfig(voxel_mm=0.5)


@pytest.fixture(scope="module")
def cavity(nasal_cfg):
    from pipeline.phantom.nasal import make_nasal_cavity

    return make_nasal_cavity(nasal_cfg, seed=1)


def test_closed_manifold_surface(cavity):
    f = cavity.faces
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all(), "every edge must be shared by exactly two triangles (a closed surface)"
    # consistently oriented: each directed edge appears once
    d = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(d, axis=0)) == len(d)
    # normals into the air: the enclosed volume from the divergence theorem is negative for
    # inward-pointing normals
    v = cavity.vertices_mm[f]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0
    assert vol < -5000.0, f"enclosed volume {vol:.0f} mm^3 (negative = normals into the air)"


def test_meatus_at_least_3_mm_wide(cavity, nasal_cfg):
    from pipeline.phantom.anatomy import _Closest
    from pipeline.phantom.nasal import meatus_probe_points

    cl = _Closest(cavity.vertices_mm, cavity.faces)
    for name, pts in meatus_probe_points(nasal_cfg).items():
        sd = cl.query(pts)[2]
        assert (sd > 0).all(), f"{name}: probe points outside the air"
        assert 2 * sd.min() >= 3.0, f"{name} meatus only {2 * sd.min():.2f} mm wide"


def test_turbinates_narrow_the_cavity(cavity, nasal_cfg):
    """A vertical line through the turbinates crosses the wall several times (slits, not a tube)."""
    from pipeline._o3d import o3d

    off = cavity.vertices_mm.mean(0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((cavity.vertices_mm - off).astype(np.float32)),
                        o3d.core.Tensor(cavity.faces.astype(np.uint32)))
    x = nasal_cfg.meatus_mm + 0.6 * nasal_cfg.middle_radius_mm
    ray = np.array([[x, -5.0, 0.6 * nasal_cfg.length_mm, 0.0, 1.0, 0.0]]) - np.r_[off, 0, 0, 0]
    n = int(scene.count_intersections(o3d.core.Tensor(ray.astype(np.float32))).numpy()[0])
    # floor, roof (or the narrowing lateral wall above the superior turbinate), two per turbinate
    # below it (the superior one merges with the lateral wall at this x)
    assert n >= 6, f"only {n} wall crossings: floor, roof and two per inferior/middle turbinate expected"


def test_camera_path_keeps_clearance(cavity):
    from pipeline.config import load_config
    from pipeline.phantom.anatomy import _Closest
    from pipeline.phantom.render import camera_path
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "phantom-nasal.yaml").phantom
    poses = camera_path(cavity, cfg.path, 40, seed=1)
    sd = _Closest(cavity.vertices_mm, cavity.faces).query(poses[:, :3, 3])[2]
    assert sd.min() >= 1.5, f"camera {sd.min():.2f} mm from the wall"
    # it flies through the meatus into the nasopharynx (behind the septum's posterior end)
    z = poses[:, 2, 3]
    assert z[0] < 0.2 * cfg.nasal.length_mm and z[-1] > 0.6 * cfg.nasal.length_mm
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum() > 30.0


def test_nasal_phantom_ct_iso_surface_is_the_wall(tmp_path):
    from pipeline.config import load_config
    from pipeline.phantom import run
    from tests.phantom.test_ct import _check_iso_surface
    from pathlib import Path

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "phantom-nasal.yaml").phantom
    cfg.nasal.voxel_mm = 0.6
    cfg.ct.voxel_mm = 0.8
    cfg.endoscope.frames = 3
    cfg.endoscope.width, cfg.endoscope.height = 96, 80
    cfg.write_video = False
    run(cfg, out_dir=tmp_path / "nasal")
    _check_iso_surface(tmp_path / "nasal")


def test_air_path_through_a_mesh_that_is_not_a_tube(cavity):
    """The max-clearance route through the enclosed air (used for the open nasal patches) keeps its
    clearance and runs from the start deep into the cavity."""
    from pipeline.phantom.anatomy import _Closest
    from pipeline.phantom.nasal import air_path

    start = cavity.centerline_mm[0]
    p = air_path(cavity.vertices_mm, cavity.faces, start, min_clearance_mm=1.5, voxel_mm=1.0)
    sd = _Closest(cavity.vertices_mm, cavity.faces).query(p)[2]
    assert sd.min() >= 1.4, f"path {sd.min():.2f} mm from the wall"
    assert np.linalg.norm(p[0] - start) < 3.0
    assert np.linalg.norm(p[-1] - start) > 30.0
