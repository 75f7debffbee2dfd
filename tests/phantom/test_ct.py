"""The CT volume: HU values, affine, and its -400 HU iso-surface on the true wall (half a voxel)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from pipeline._o3d import o3d


def _iso_surface_mm(ct_path):
    img = sitk.ReadImage(str(ct_path))
    hu = sitk.GetArrayFromImage(img).astype(np.float32)  # (z, y, x)
    spacing = np.array(img.GetSpacing())
    origin = np.array(img.GetOrigin())
    assert np.allclose(np.array(img.GetDirection()).reshape(3, 3), np.eye(3))
    v, f, _, _ = marching_cubes(hu, level=-400.0, spacing=tuple(spacing[::-1]))
    return v[:, ::-1] + origin, hu, img


def _closest(points, V, F):
    off = V.mean(0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((V - off).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor((points - off).astype(np.float32)))
    cp = ans["points"].numpy().astype(np.float64) + off
    return np.linalg.norm(points - cp, axis=1), ans["primitive_ids"].numpy().astype(np.int64)


def _check_iso_surface(phantom_dir):
    """The -400 HU iso-surface = the wall of ct_mesh.ply (where the lumen is open, the CT closes it
    with flat caps across the open ends; iso points nearest to a cap are checked against the caps)."""
    from pipeline.phantom.anatomy import cap_open_ends

    info = json.loads((phantom_dir / "phantom.json").read_text(encoding="utf-8"))
    ctc = info["config"]["ct"]
    voxel = ctc["voxel_mm"]
    iso, hu, img = _iso_surface_mm(phantom_dir / "ct.nii.gz")
    assert np.allclose(img.GetSpacing(), voxel) and np.allclose(img.GetOrigin(), info["ct"]["origin_mm"])
    m = o3d.io.read_triangle_mesh(str(phantom_dir / "ct_mesh.ply"))
    V, F = np.asarray(m.vertices), np.asarray(m.triangles).astype(np.int64)
    d_wall, _ = _closest(iso, V, F)
    CV, CF, n_caps = cap_open_ends(V, F)
    d_capped, fid = _closest(iso, CV, CF)
    on_cap = fid >= len(F)
    near = d_capped < ctc["body_thickness_mm"] / 2
    wall = near & ~on_cap
    assert wall.sum() > 1000 and on_cap[near].mean() < 0.2
    # every iso-surface point near the airway is within half a voxel of the (capped) surface, and
    # those nearest to the wall are within half a voxel of ct_mesh.ply itself
    assert d_capped[near].max() <= 0.5 * voxel, f"max {d_capped[near].max():.3f} mm"
    assert d_wall[wall].max() <= 0.5 * voxel, f"max {d_wall[wall].max():.3f} mm, p99 {np.percentile(d_wall[wall], 99):.3f}"
    # the rest is the body surface (skin), body_thickness_mm from the wall
    skin = ~near
    assert np.percentile(np.abs(d_capped[skin] - ctc["body_thickness_mm"]), 99) < 2 * voxel
    # and the wall is complete: every mesh vertex has an iso-surface point nearby
    vd, _ = cKDTree(iso).query(V)
    assert np.percentile(vd, 99.5) < voxel
    return hu, img, ctc


def test_ct_iso_surface_is_the_wall_procedural(tiny_phantom):
    hu, img, ctc = _check_iso_surface(tiny_phantom)
    # HU levels: lumen air, tissue, outside air, with the configured noise
    assert np.isclose(np.median(hu[hu < -800]), ctc["air_hu"], atol=5)
    tissue = hu[(hu > -100) & (hu < 200)]
    assert abs(np.median(tissue) - ctc["tissue_hu"]) < 5
    assert 0.5 * ctc["noise_hu"] < np.std(tissue[np.abs(tissue - ctc["tissue_hu"]) < 4 * ctc["noise_hu"]]) < 1.5 * ctc["noise_hu"]
    assert hu.max() > ctc["bone_hu"] - 100  # some bone
    # the lumen is one air region enclosed by tissue, apart from the outside air
    from scipy import ndimage

    lab, n = ndimage.label(hu < -400)
    assert n == 2
    border = np.unique(np.concatenate([lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(), lab[:, -1].ravel(),
                                       lab[:, :, 0].ravel(), lab[:, :, -1].ravel()]))
    assert len(set(border) - {0}) == 1  # only the outside touches the volume border


def test_ct_affine_maps_the_centreline_into_air(tiny_phantom):
    img = sitk.ReadImage(str(tiny_phantom / "ct.nii.gz"))
    cl = np.load(tiny_phantom / "ground_truth" / "centerline_mm.npy")
    vals = []
    for p in cl[10:-10:10]:
        idx = img.TransformPhysicalPointToIndex(tuple(float(x) for x in p))
        vals.append(img[idx])
    assert max(vals) < -800
    # a point 3 mm outside the wall (through the nearest vertex) is tissue
    m = o3d.io.read_triangle_mesh(str(tiny_phantom / "ct_mesh.ply"))
    V = np.asarray(m.vertices)
    p = cl[len(cl) // 2]
    q = V[np.argmin(np.linalg.norm(V - p, axis=1))]
    out = q + 3.0 * (q - p) / np.linalg.norm(q - p)
    assert -100 < img[img.TransformPhysicalPointToIndex(tuple(out))] < 200


@pytest.mark.slow
def test_ct_iso_surface_is_the_wall_real_airway(tmp_path):
    from pipeline.phantom import run

    from .conftest import real_airway_paths, small_config

    cfg = small_config()
    cfg.endoscope.frames = 2
    cfg.write_video = False
    cfg.ct.body_thickness_mm, cfg.ct.air_margin_mm = 5.0, 2.0  # a thinner body halves the volume
    run(cfg, out_dir=tmp_path / "real", mesh=real_airway_paths(), mesh_units="cm")
    _check_iso_surface(tmp_path / "real")


def test_ct_deterministic_for_a_seed(tiny_phantom, small_airway):
    from pipeline.phantom.ct_volume import make_ct

    from .conftest import small_config

    cfg = small_config()
    vol = make_ct(small_airway, cfg.ct, cfg.seed)
    saved = sitk.GetArrayFromImage(sitk.ReadImage(str(tiny_phantom / "ct.nii.gz")))
    assert np.array_equal(vol.hu, saved)
