"""PLY and VTK writers: round-trips, foreign files, corrupt files."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline._o3d import o3d
from pipeline.errors import InputError
from pipeline.report.ply import read_ply, write_ply
from pipeline.report.vtk import write_vtk_polydata


def read_legacy_vtk(path):
    """Tiny independent reader of binary legacy VTK POLYDATA (points, triangles, point scalars, normals)."""
    raw = open(path, "rb").read()
    pos = 0

    def line():
        nonlocal pos
        end = raw.index(b"\n", pos)
        s = raw[pos:end].decode()
        pos = end + 1
        return s

    assert line().startswith("# vtk DataFile Version")
    line()
    assert line() == "BINARY"
    assert line() == "DATASET POLYDATA"
    out = {"scalars": {}}
    n = None
    while pos < len(raw):
        words = line().split()
        if not words:
            continue
        if words[0] == "POINTS":
            n = int(words[1])
            out["points"] = np.frombuffer(raw, ">f4", 3 * n, pos).reshape(n, 3)
            pos += 12 * n
        elif words[0] == "POLYGONS":
            size = int(words[2])
            cells = np.frombuffer(raw, ">i4", size, pos).reshape(-1, 4)
            assert np.all(cells[:, 0] == 3)
            out["faces"] = cells[:, 1:]
            pos += 4 * size
        elif words[0] == "POINT_DATA":
            assert int(words[1]) == n
        elif words[0] == "SCALARS":
            assert line() == "LOOKUP_TABLE default"
            out["scalars"][words[1]] = np.frombuffer(raw, ">f4", n, pos)
            pos += 4 * n
        elif words[0] == "NORMALS":
            out["normals"] = np.frombuffer(raw, ">f4", 3 * n, pos).reshape(n, 3)
            pos += 12 * n
        else:
            raise AssertionError(f"unexpected VTK keyword {words[0]}")
    return out


def test_ply_round_trip_keeps_all_properties(tmp_path, tube):
    rng = np.random.default_rng(0)
    n = len(tube.vertices)
    colors = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    d = rng.normal(size=n)
    write_ply(tmp_path / "m.ply", tube.vertices, faces=tube.faces, normals=tube.normals, colors=colors,
              scalars={"distance_mm": d, "confidence": d * 2}, comments=["units mm"])
    back = read_ply(tmp_path / "m.ply")
    np.testing.assert_allclose(back.vertices, tube.vertices, atol=1e-5)
    np.testing.assert_array_equal(back.faces, tube.faces)
    np.testing.assert_allclose(back.normals, tube.normals, atol=1e-6)
    np.testing.assert_array_equal(back.colors, colors)
    np.testing.assert_allclose(back.scalars["distance_mm"], d, rtol=1e-6)
    assert set(back.scalars) == {"distance_mm", "confidence"}
    # a plain viewer's reader (Open3D) opens it too
    m = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert len(m.triangles) == len(tube.faces)
    np.testing.assert_allclose(np.asarray(m.vertex_colors) * 255, colors, atol=0.5)


@pytest.mark.parametrize("ascii", [True, False])
def test_reads_open3d_point_clouds(tmp_path, ascii):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(500, 3)) * 10
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.colors = o3d.utility.Vector3dVector(rng.uniform(size=(500, 3)))
    pcd.normals = o3d.utility.Vector3dVector(rng.normal(size=(500, 3)))
    o3d.io.write_point_cloud(str(tmp_path / "c.ply"), pcd, write_ascii=ascii)
    back = read_ply(tmp_path / "c.ply")
    np.testing.assert_allclose(back.vertices, p, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(back.colors, np.round(np.asarray(pcd.colors) * 255).astype(np.uint8))
    np.testing.assert_allclose(back.normals, np.asarray(pcd.normals), atol=1e-5)
    assert back.faces is None


def test_ascii_quads_are_fan_triangulated(tmp_path):
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 2\n4 0 1 2 3\n3 1 4 2\n")
    back = read_ply(tmp_path / "q.ply")
    np.testing.assert_array_equal(back.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])


def test_corrupt_ply_raises_input_error(tmp_path):
    write_ply(tmp_path / "ok.ply", np.zeros((100, 3)))
    raw = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[: len(raw) - 50])
    with pytest.raises(InputError, match="truncated"):
        read_ply(tmp_path / "cut.ply")
    (tmp_path / "no.ply").write_text("solid x\n")
    with pytest.raises(InputError, match="not a PLY"):
        read_ply(tmp_path / "no.ply")
    with pytest.raises(InputError, match="not found"):
        read_ply(tmp_path / "missing.ply")
    head = "ply\nformat ascii 1.0\nelement vertex 1\n"
    (tmp_path / "half.ply").write_text(head + "property half x\nproperty float y\nproperty float z\nend_header\n1 2 3\n")
    with pytest.raises(InputError, match="unsupported PLY property 'property half x'"):
        read_ply(tmp_path / "half.ply")
    (tmp_path / "nocount.ply").write_text("ply\nformat ascii 1.0\nelement vertex\nend_header\n")
    with pytest.raises(InputError, match="malformed PLY header"):
        read_ply(tmp_path / "nocount.ply")


def test_vtk_round_trip(tmp_path, tube):
    cov = np.linspace(0, 5, len(tube.vertices))
    err = np.where(np.arange(len(tube.vertices)) % 3 == 0, np.nan, cov - 2)
    write_vtk_polydata(tmp_path / "m.vtk", tube.vertices, tube.faces, normals=tube.normals,
                       point_scalars={"coverage_distance_mm": cov, "signed_error_mm": err})
    back = read_legacy_vtk(tmp_path / "m.vtk")
    np.testing.assert_allclose(back["points"], tube.vertices, atol=1e-5)
    np.testing.assert_array_equal(back["faces"], tube.faces)
    np.testing.assert_allclose(back["normals"], tube.normals, atol=1e-6)
    np.testing.assert_allclose(back["scalars"]["coverage_distance_mm"], cov, rtol=1e-6)
    np.testing.assert_array_equal(np.isnan(back["scalars"]["signed_error_mm"]), np.isnan(err))


def test_vtk_opens_in_vtk_itself(tmp_path, tube):
    """The reader ParaView and 3D Slicer use (skipped unless the optional ``vtk`` wheel is installed)."""
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    cov = np.linspace(0, 5, len(tube.vertices))
    write_vtk_polydata(tmp_path / "m.vtk", tube.vertices, tube.faces, normals=tube.normals,
                       point_scalars={"coverage_distance_mm": cov, "covered": (cov < 2).astype(float)})
    r = vtk.vtkPolyDataReader()
    r.SetFileName(str(tmp_path / "m.vtk"))
    r.ReadAllScalarsOn()
    r.Update()
    poly = r.GetOutput()
    assert poly.GetNumberOfPoints() == len(tube.vertices) and poly.GetNumberOfPolys() == len(tube.faces)
    np.testing.assert_allclose(vtk_to_numpy(poly.GetPointData().GetArray("coverage_distance_mm")), cov, rtol=1e-6)
    assert poly.GetPointData().GetNormals() is not None


def test_vtp_opens_in_vtk_itself(tmp_path, tube):
    """The XML PolyData files (mesh and point cloud) read back by VTK's own XML reader."""
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    from pipeline.report.vtk import write_vtp_polydata

    err = np.linspace(-1, 1, len(tube.vertices))
    err[::7] = np.nan
    far = tube.vertices + 1e6  # float64 positions keep sub-micrometre detail far from the origin
    for faces in (tube.faces, None):
        path = write_vtp_polydata(tmp_path / "m.vtp", far, faces, normals=tube.normals,
                                  point_scalars={"signed_error_mm": err, "covered": (err > 0).astype(float)})
        r = vtk.vtkXMLPolyDataReader()
        r.SetFileName(str(path))
        r.Update()
        poly = r.GetOutput()
        assert poly.GetNumberOfPoints() == len(far)
        if faces is None:
            assert poly.GetNumberOfVerts() == len(far) and poly.GetNumberOfPolys() == 0
        else:
            assert poly.GetNumberOfPolys() == len(faces)
            conn = vtk_to_numpy(poly.GetPolys().GetConnectivityArray()).reshape(-1, 3)
            np.testing.assert_array_equal(conn, faces)
        np.testing.assert_array_equal(vtk_to_numpy(poly.GetPoints().GetData()), far)
        back = vtk_to_numpy(poly.GetPointData().GetArray("signed_error_mm"))
        np.testing.assert_allclose(back, err.astype(np.float32), rtol=0, equal_nan=True)
        np.testing.assert_allclose(vtk_to_numpy(poly.GetPointData().GetNormals()), tube.normals, atol=1e-6)
