import json

import numpy as np
import pytest

from pipeline.ct.config import CtConfig
from pipeline.ct.stage import run
from pipeline.errors import InputError

from ..conftest import shared_path
from .conftest import open_cylinder, tube_volume


def _read_ply(path):
    from pipeline._o3d import o3d

    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices), np.asarray(m.triangles), np.asarray(m.vertex_normals)


def _write_image(path, hu, spacing, origin=(10.0, -20.0, 5.0), direction=None):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(hu)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    if direction is not None:
        img.SetDirection(np.asarray(direction, float).ravel().tolist())
    sitk.WriteImage(img, str(path))
    return img


@pytest.mark.parametrize("suffix", [".nii.gz", ".nrrd", ".mha"])
def test_volume_tube_surface_radius_and_normals(tmp_path, suffix):
    hu, spacing = tube_volume()
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)  # a rotated image frame
    origin = np.array([10.0, -20.0, 5.0])
    _write_image(tmp_path / f"ct{suffix}", hu, spacing, origin, R)
    res = run(CtConfig(smoothing_iterations=0), source=tmp_path / f"ct{suffix}", out_dir=tmp_path / "out")
    V, F, N = _read_ply(res.mesh)
    # the lumen axis: image x=y=centre line, along image z; in physical space through origin + R @ centre
    ny, nx = hu.shape[1:]
    c_idx = np.array([(nx - 1) / 2 * spacing[0], (ny - 1) / 2 * spacing[1], 0.0])
    axis_pt = origin + R @ c_idx
    axis_dir = R @ [0, 0, 1.0]
    rel = V - axis_pt
    radial = rel - np.outer(rel @ axis_dir, axis_dir)
    r = np.linalg.norm(radial, axis=1)
    inner = r < 12  # the lumen wall (the body's outer surface is not extracted)
    assert inner.all(), "only the airway component may be extracted"
    # the -400 HU iso-surface of the linear ramp lies at radius 8 + (600/1040 - 0.5) voxel
    expected = 8.0 + (600 / 1040 - 0.5) * spacing[0]
    mid = np.abs(rel @ axis_dir - hu.shape[0] * spacing[2] / 2) < 15  # away from the cut ends
    assert abs(np.median(r[mid]) - expected) < 0.1
    # vertex normals point into the lumen (towards the axis)
    assert np.mean(np.sum(N[mid] * -radial[mid], axis=1) > 0) > 0.99
    info = json.loads(res.summary.read_text(encoding="utf-8"))
    assert info["source_kind"] == "volume" and info["threshold"] == -400
    assert info["n_faces"] == len(F) > 0


def test_volume_seed_point_selects_component(tmp_path):
    hu, spacing = tube_volume()
    # a pocket inside the body, away from the lumen: r ~ 12 mm
    hu[20:26, 23:26, 37:40] = -1000
    img = _write_image(tmp_path / "ct.nii.gz", hu, spacing, (0.0, 0.0, 0.0))
    pocket_centre = img.TransformContinuousIndexToPhysicalPoint((38.0, 24.0, 22.5))
    res = run(CtConfig(smoothing_iterations=0, seed_point_mm=list(pocket_centre)), source=tmp_path / "ct.nii.gz", out_dir=tmp_path / "o")
    V, F, N = _read_ply(res.mesh)
    assert np.max(np.linalg.norm(V - np.array(pocket_centre), axis=1)) < 5
    # automatic choice: the lumen (the larger inner region)
    res = run(CtConfig(smoothing_iterations=0), source=tmp_path / "ct.nii.gz", out_dir=tmp_path / "o2")
    assert res.extent_mm[2] > 40


def test_volume_errors(tmp_path):
    tissue = np.full((10, 10, 10), 40.0, np.float32)
    _write_image(tmp_path / "noair.nii.gz", tissue, (1, 1, 1))
    with pytest.raises(InputError, match="no air|holds no air"):
        run(CtConfig(hu_offset="none"), source=tmp_path / "noair.nii.gz", out_dir=tmp_path / "o")
    hu, spacing = tube_volume()
    _write_image(tmp_path / "ct.nii.gz", hu, spacing, (0, 0, 0))
    with pytest.raises(InputError, match="outside the CT volume"):
        run(CtConfig(seed_point_mm=[1e4, 0, 0]), source=tmp_path / "ct.nii.gz", out_dir=tmp_path / "o")
    with pytest.raises(InputError, match="not in air"):
        run(CtConfig(seed_point_mm=[0.5 * 47 * 0.8 + 12, 0.5 * 47 * 0.8, 30]), source=tmp_path / "ct.nii.gz", out_dir=tmp_path / "o")
    with pytest.raises(InputError, match="not found"):
        run(CtConfig(), source=tmp_path / "missing.nii.gz", out_dir=tmp_path / "o")


def test_dicom_series(tmp_path):
    import SimpleITK as sitk

    hu, spacing = tube_volume(shape=(20, 40, 40))
    folder = tmp_path / "dicom"
    folder.mkdir()
    img = sitk.Cast(sitk.GetImageFromArray(hu), sitk.sitkInt16)
    img.SetSpacing(spacing)
    w = sitk.ImageFileWriter()
    w.KeepOriginalImageUIDOn()
    for k in range(img.GetDepth()):
        sl = img[:, :, k]
        for tag, val in [("0020|000e", "1.2.3.4.5"), ("0020|0013", str(k + 1)), ("0008|0060", "CT"),
                         ("0020|0032", "\\".join(map(str, img.TransformIndexToPhysicalPoint((0, 0, k))))),
                         ("0020|0037", "1\\0\\0\\0\\1\\0"), ("0028|0030", f"{spacing[1]}\\{spacing[0]}"), ("0018|0050", str(spacing[2]))]:
            sl.SetMetaData(tag, val)
        w.SetFileName(str(folder / f"s{k:03d}.dcm"))
        w.Execute(sl)
    res = run(CtConfig(smoothing_iterations=0), source=folder, out_dir=tmp_path / "o")
    assert res.source_kind == "volume" and res.n_faces > 100
    assert 15.5 < res.extent_mm[0] < 16.8  # lumen diameter: 2 x (8 + 0.077 x 0.8) mm


def test_mesh_units_checks(tmp_path):
    import trimesh

    V, F = open_cylinder(radius=0.008, height=0.1)  # an airway in metres
    trimesh.Trimesh(V, F).export(tmp_path / "m.stl")
    with pytest.raises(InputError, match="looks like metres; pass --units m"):
        run(CtConfig(), source=tmp_path / "m.stl", out_dir=tmp_path / "o")
    res = run(CtConfig(units="m"), source=tmp_path / "m.stl", out_dir=tmp_path / "o")
    assert abs(res.extent_mm[2] - 100) < 1e-3 and res.warnings == []
    V, F = open_cylinder(radius=0.8, height=10.0)  # centimetres read as mm: plausible but small
    trimesh.Trimesh(V, F).export(tmp_path / "c.stl")
    res = run(CtConfig(), source=tmp_path / "c.stl", out_dir=tmp_path / "o2")
    assert any("centimetres" in w for w in res.warnings)
    assert json.loads(res.summary.read_text(encoding="utf-8"))["warnings"] == res.warnings


def test_real_airway_patches():
    base = shared_path("upper-airway-pd01")
    import tempfile
    from pathlib import Path

    from tests.fixtures.registration import centreline_of_tube

    with tempfile.TemporaryDirectory() as d:
        res = run(CtConfig(units="cm"), source=[base / f"{n}.stl.gz" for n in ("pharynx", "larynx", "trachea")], out_dir=Path(d))
        V, F, N = _read_ply(res.mesh)
    assert 150 < max(res.extent_mm) < 260 and res.warnings == []
    # normals point towards the tube's centreline for the vast majority of vertices
    cl = centreline_of_tube(V)
    from scipy.spatial import cKDTree

    _, j = cKDTree(cl).query(V)
    to_axis = cl[j] - V
    assert np.mean(np.sum(N * to_axis, axis=1) > 0) > 0.9


def test_real_head_ct_smoke(tmp_path):
    src = shared_path("head-ct-headsq", "quarter.nhdr")
    res = run(CtConfig(), source=src, out_dir=tmp_path)
    V, F, N = _read_ply(res.mesh)
    assert res.n_faces > 1000 and any("HU + 1024" in w for w in res.warnings)
    # the normals point into air: sample the volume a little along them
    import SimpleITK as sitk
    from scipy import ndimage

    from pipeline.ct.volume import read_volume

    img = read_volume(src)
    vol = sitk.GetArrayFromImage(img)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(V), 300, replace=False)
    probe = V[pick] + 1.5 * N[pick]
    idx = np.array([img.TransformPhysicalPointToContinuousIndex(p.tolist()) for p in probe])[:, ::-1]
    vals = ndimage.map_coordinates(vol, idx.T, order=1)
    assert np.mean(vals < 624) > 0.8


def test_cli_module(tmp_path):
    import argparse

    import trimesh

    from pipeline.config import Config
    from pipeline.cli import ct as cli

    V, F = open_cylinder()
    trimesh.Trimesh(V, F).export(tmp_path / "m.stl")
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args([str(tmp_path / "m.stl"), "--out", str(tmp_path / "o"), "--units", "mm"])
    assert cli.main(args, Config()) == 0
    assert (tmp_path / "o" / "ct_mesh.ply").exists() and (tmp_path / "o" / "ct.json").exists()
    with pytest.raises(SystemExit):
        parser.parse_args([str(tmp_path / "m.stl"), "--out", "o", "--seed-point", "1,2"])


def test_phantom_ct_volume(tmp_path):
    """The phantom's CT: its -400 HU iso-surface is the phantom airway wall."""
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import AirwayConfig, CtVolumeConfig
    from pipeline.phantom.ct_volume import make_ct
    from pipeline.spatial import CovarianceTree

    a = make_airway(AirwayConfig(bifurcation=True, target_triangles=20_000), 0)
    make_ct(a, CtVolumeConfig(voxel_mm=1.0), 0).save(tmp_path / "ct.nii.gz")
    res = run(CtConfig(), source=tmp_path / "ct.nii.gz", out_dir=tmp_path / "out")
    V, F, N = _read_ply(res.mesh)
    q = CovarianceTree(a.vertices_mm, a.faces).closest_points(V)
    on_wall = q.distances < 0.3
    assert np.median(q.distances) < 0.1
    assert on_wall.mean() > 0.9  # the rest: the CT lumen's closed ends, which the open mesh lacks
    tri = a.vertices_mm[a.faces[q.faces[on_wall]]]
    n_ref = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # the phantom's normals point into the lumen
    assert np.mean(np.sum(N[on_wall] * n_ref, axis=1) > 0) > 0.99


def _tube_labels(shape=(60, 48, 48), spacing=(1.0, 0.8, 0.8), with_body=False):
    """A segmentation label map of :func:`tube_volume`'s anatomy: 1 in the lumen (r < 8 mm),
    optionally 2 in the body wall (8-16 mm), 0 elsewhere."""
    nz, ny, nx = shape
    sz, sy, sx = spacing
    _, y, x = np.meshgrid(np.arange(nz) * sz, (np.arange(ny) - (ny - 1) / 2) * sy, (np.arange(nx) - (nx - 1) / 2) * sx, indexing="ij")
    r = np.hypot(x, y)
    lab = np.where(r < 8.0, 1, 0).astype(np.uint8)
    if with_body:
        lab[(r >= 8.0) & (r < 16.0)] = 2
    return lab, (sx, sy, sz), r


def test_a_segmentation_label_map_gives_the_airway_wall(tmp_path):
    """A label map (as 3D Slicer exports a segmentation) is no CT: the airway is its label,
    the wall the label's boundary, normals into the lumen."""
    lab, spacing, _ = _tube_labels()
    _write_image(tmp_path / "seg.nii.gz", lab, spacing, origin=(0.0, 0.0, 0.0))
    res = run(CtConfig(smoothing_iterations=0), source=tmp_path / "seg.nii.gz", out_dir=tmp_path / "out")
    V, F, N = _read_ply(res.mesh)
    ny, nx = lab.shape[1:]
    c = np.array([(nx - 1) / 2 * spacing[0], (ny - 1) / 2 * spacing[1]])
    radial = np.c_[V[:, :2] - c, np.zeros(len(V))]
    r = np.linalg.norm(radial, axis=1)
    mid = np.abs(V[:, 2] - lab.shape[0] * spacing[2] / 2) < 15
    assert np.all(r < 9.0), "only the label's boundary: no cut caps at the ends, nothing else"
    assert abs(np.median(r[mid]) - 8.0) < 0.3  # the 0.5 level of the mask, within a voxel's staircase
    assert np.mean(np.sum(N[mid] * -radial[mid], axis=1) > 0) > 0.99
    info = json.loads(res.summary.read_text(encoding="utf-8"))
    assert info["volume"]["label_map"] == {"labels": [1], "label": 1}


def test_a_label_map_with_several_labels_needs_the_airways(tmp_path, capsys):
    from pipeline.cli import main

    lab, spacing, _ = _tube_labels(with_body=True)
    _write_image(tmp_path / "seg.nrrd", lab, spacing)
    assert main(["ct", str(tmp_path / "seg.nrrd"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seg.nrrd" in err[0] and "labels 1, 2" in err[0] and "ct.label" in err[0]
    res = run(CtConfig(label=1, smoothing_iterations=0), source=tmp_path / "seg.nrrd", out_dir=tmp_path / "o1")
    V, _, _ = _read_ply(res.mesh)
    ny, nx = lab.shape[1:]
    r = np.hypot(V[:, 0] - 10.0 - (nx - 1) / 2 * spacing[0], V[:, 1] + 20.0 - (ny - 1) / 2 * spacing[1])
    assert np.all(r < 9.0)
    with pytest.raises(InputError, match="ct.label 3 is not in the label map"):
        run(CtConfig(label=3), source=tmp_path / "seg.nrrd", out_dir=tmp_path / "o3")


def test_a_ct_is_not_taken_for_a_label_map():
    import SimpleITK as sitk

    from pipeline.ct.volume import label_values

    hu, _ = tube_volume()
    assert label_values(sitk.GetImageFromArray(hu)) is None
    assert label_values(sitk.GetImageFromArray((hu + 1024).astype(np.uint16))) is None  # stored as HU + 1024
    assert list(label_values(sitk.GetImageFromArray(_tube_labels()[0]))) == [0, 1]
