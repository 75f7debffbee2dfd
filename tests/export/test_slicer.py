"""Slicer export read back by the tools Slicer is built on: the transform by SimpleITK, the models by
VTK, the markups against the fields of Slicer's markups schema; bad runs are one-line errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from pipeline.export.slicer import LPS_FROM_RAS, export_slicer, read_vtp_polydata
from pipeline.geometry import apply, invert


@pytest.fixture(scope="module")
def exported(registered_run, tmp_path_factory):
    return export_slicer(registered_run.run_dir, tmp_path_factory.mktemp("out") / "slicer")


def test_transform_read_by_simpleitk_maps_cloud_to_ct(registered_run, exported):
    import SimpleITK as sitk

    tx = sitk.ReadTransform(str(exported.transform))
    rng = np.random.default_rng(0)
    pts = np.concatenate([registered_run.cloud_points[:50], rng.normal(size=(50, 3)) * 100])
    expected = apply(registered_run.T_ct_from_cloud, pts)  # the run's CT is LPS here (a mesh, auto)
    # ITK convention: the file maps fixed (CT) -> moving (cloud); its inverse is T_ct_from_cloud
    got = np.array([tx.GetInverse().TransformPoint(tuple(p)) for p in pts])
    assert np.max(np.abs(got - expected)) < 1e-6
    back = np.array([tx.TransformPoint(tuple(p)) for p in expected])
    assert np.max(np.abs(back - pts)) < 1e-6 * np.max(np.abs(pts))


def test_models_read_by_vtk_in_lps_with_scalars(registered_run, exported):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    def read(name):
        r = vtk.vtkXMLPolyDataReader()
        r.SetFileName(str(exported.out_dir / name))
        r.Update()
        return r.GetOutput()

    cloud = read("aligned_cloud.vtp")
    pts = vtk_to_numpy(cloud.GetPoints().GetData())
    np.testing.assert_allclose(pts, apply(registered_run.T_ct_from_cloud, registered_run.cloud_points), atol=1e-3)
    assert cloud.GetPointData().GetScalars().GetName() == "distance_mm"
    assert cloud.GetPointData().GetArray("confidence") is not None
    d = vtk_to_numpy(cloud.GetPointData().GetArray("distance_mm"))
    assert np.median(np.abs(d)) < 0.3  # the cloud was cut from the wall with 0.1 mm noise
    ct = read("ct_errormap.vtp")
    assert ct.GetNumberOfPolys() > 1000
    for name in ("coverage_distance_mm", "covered", "signed_error_mm"):
        assert ct.GetPointData().GetArray(name) is not None
    cov = vtk_to_numpy(ct.GetPointData().GetArray("coverage_distance_mm"))
    assert 0.05 < np.mean(cov < 2.0) < 0.95  # part of the CT is covered by the cloud, not all
    surf = read("aligned_surface.vtp")
    assert surf.GetNumberOfPolys() > 100 and surf.GetPointData().GetScalars().GetName() == "distance_mm"
    raw = read("cloud_unaligned.vtp")
    np.testing.assert_allclose(vtk_to_numpy(raw.GetPoints().GetData()), registered_run.cloud_points, rtol=1e-6, atol=1e-5)


def test_markups_curve_follows_the_schema_and_the_true_path(registered_run, exported):
    doc = json.loads(exported.markups.read_text())
    assert doc["@schema"].endswith("markups-schema-v1.0.3.json#")
    (m,) = doc["markups"]
    assert m["type"] == "Curve" and m["coordinateSystem"] == "LPS" and m["coordinateUnits"] == "mm"
    for key, typ in (("locked", bool), ("fixedNumberOfControlPoints", bool), ("labelFormat", str),
                     ("lastUsedControlPointNumber", int), ("controlPoints", list), ("measurements", list), ("display", dict)):
        assert isinstance(m[key], typ), key
    pts = m["controlPoints"]
    assert len(pts) == len(registered_run.keyframes) == m["lastUsedControlPointNumber"]
    for cp in pts:
        assert set(cp) >= {"id", "label", "description", "associatedNodeID", "position", "orientation", "selected",
                           "locked", "visibility", "positionStatus"}
        assert cp["positionStatus"] in ("undefined", "preview", "defined") and len(cp["position"]) == 3
        R = np.asarray(cp["orientation"]).reshape(3, 3)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0
    P = np.array([cp["position"] for cp in pts])
    np.testing.assert_allclose(P, registered_run.T_ct_from_camera[:, :3, 3], atol=1e-6)
    R0 = np.asarray(pts[0]["orientation"]).reshape(3, 3)
    np.testing.assert_allclose(R0, registered_run.T_ct_from_camera[0, :3, :3], atol=1e-9)  # columns = camera axes


def test_trajectory_in_the_run_folder_and_csv(registered_run, exported):
    doc = json.loads(exported.trajectory_json.read_text())
    assert exported.trajectory_json.parent == registered_run.run_dir / "trajectory"
    T = np.array([f["T_ct_from_camera"] for f in doc["frames"]])
    np.testing.assert_allclose(T, registered_run.T_ct_from_camera, atol=1e-6)
    rows = list(csv.DictReader(exported.trajectory_csv.open()))
    assert [int(r["source_index"]) for r in rows] == registered_run.keyframes.tolist()
    from scipy.spatial.transform import Rotation

    r = rows[3]
    q = [float(r[k]) for k in ("qx", "qy", "qz", "qw")]
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[3, :3, :3], atol=1e-6)
    np.testing.assert_allclose([float(r[k]) for k in ("x_lps_mm", "y_lps_mm", "z_lps_mm")], T[3, :3, 3], atol=1e-5)


def test_ras_ct_is_converted_to_lps(registered_run, tmp_path):
    import SimpleITK as sitk

    res = export_slicer(registered_run.run_dir, tmp_path / "ras", ct_space="RAS")
    p = registered_run.cloud_points[:20]
    tx = sitk.ReadTransform(str(res.transform))
    got = np.array([tx.GetInverse().TransformPoint(tuple(q)) for q in p])
    np.testing.assert_allclose(got, apply(LPS_FROM_RAS @ registered_run.T_ct_from_cloud, p), atol=1e-6)
    pts, faces, data = read_vtp_polydata(res.models["ct_errormap.vtp"])
    pts_ref, _, _ = read_vtp_polydata(registered_run.run_dir / "report" / "ct_errormap.vtp")
    np.testing.assert_allclose(pts, pts_ref * [-1, -1, 1], atol=1e-9)
    assert invert(res.T_lps_from_cloud).shape == (4, 4)


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("endorecon: error:"), err
    return err[0]


def test_cli_export_and_errors(registered_run, tmp_path, capsys):
    from pipeline.cli import main

    assert main(["-q", "export", str(registered_run.run_dir), "--slicer", str(tmp_path / "s")]) == 0
    assert (tmp_path / "s" / "README.txt").is_file() and (tmp_path / "s" / "cloud_to_ct.h5").is_file()
    capsys.readouterr()
    assert main(["export", str(tmp_path / "nope"), "--slicer", str(tmp_path / "s2")]) == 2
    assert "nope" in _one_error_line(capsys)
    empty = tmp_path / "empty_run"
    (empty / "sfm").mkdir(parents=True)
    assert main(["export", str(empty), "--slicer", str(tmp_path / "s3")]) == 2
    assert "registration.json" in _one_error_line(capsys)
    failed = tmp_path / "failed_run"
    (failed / "register").mkdir(parents=True)
    (failed / "register" / "registration.json").write_text(json.dumps(
        {"T_ct_from_cloud": np.eye(4).tolist(), "success": False, "failure_reason": "ambiguous fit"}))
    assert main(["export", str(failed), "--slicer", str(tmp_path / "s4")]) == 2
    assert "ambiguous fit" in _one_error_line(capsys)
