import gzip

import numpy as np
import pytest

from pipeline.ct.mesh_io import load_ct_mesh
from pipeline.errors import InputError

from .conftest import open_cylinder, write_vtk_legacy_ascii, write_vtk_legacy_binary, write_vtp


@pytest.mark.parametrize("fmt", ["stl", "ply", "obj", "off"])
def test_trimesh_formats_roundtrip(tmp_path, fmt):
    import trimesh

    V, F = open_cylinder(sections=12, rings=4)
    path = tmp_path / f"m.{fmt}"
    trimesh.Trimesh(V, F, process=False).export(path)
    V2, F2 = load_ct_mesh(path, "mm")
    assert len(F2) == len(F)
    assert np.allclose(np.sort(V2[F2].reshape(-1, 3), axis=0), np.sort(V[F].reshape(-1, 3), axis=0), atol=1e-4)


@pytest.mark.parametrize(
    "writer,suffix",
    [(write_vtk_legacy_ascii, ".vtk"), (write_vtk_legacy_binary, ".vtk"),
     (lambda p, V, F: write_vtp(p, V, F, binary=False), ".vtp"), (lambda p, V, F: write_vtp(p, V, F, binary=True), ".vtp")],
    ids=["vtk-ascii", "vtk-binary", "vtp-ascii", "vtp-binary"],
)
def test_vtk_readers(tmp_path, writer, suffix):
    V, F = open_cylinder(sections=10, rings=3)
    path = tmp_path / f"m{suffix}"
    writer(path, V, F)
    V2, F2 = load_ct_mesh(path, "mm")
    assert np.array_equal(F2, F)
    np.testing.assert_allclose(V2, V, atol=1e-5)


def test_units_and_gzip(tmp_path):
    import trimesh

    V, F = open_cylinder(sections=8, rings=3)
    raw = tmp_path / "m.stl"
    trimesh.Trimesh(V, F, process=False).export(raw)
    gz = tmp_path / "m.stl.gz"
    gz.write_bytes(gzip.compress(raw.read_bytes()))
    V_mm, _ = load_ct_mesh(raw, "mm")
    V_cm, _ = load_ct_mesh(gz, "cm")
    V_m, _ = load_ct_mesh(raw, "m")
    np.testing.assert_allclose(V_cm, 10 * V_mm)
    np.testing.assert_allclose(V_m, 1000 * V_mm)


@pytest.mark.parametrize("encoding", ["binary", "ascii", "gz"])
def test_ply_through_the_one_ply_reader_keeps_normals(tmp_path, encoding):
    """A PLY written by Open3D (ascii or binary, or gzipped) reads with its vertex normals, in the file's order."""
    import open3d as o3d
    import trimesh

    from pipeline.io.mesh import read_surface

    V, F = open_cylinder(sections=10, rings=3)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    m.compute_vertex_normals()
    path = tmp_path / "m.ply"
    assert o3d.io.write_triangle_mesh(str(path), m, write_ascii=encoding == "ascii", write_vertex_normals=True)
    if encoding == "gz":
        path = tmp_path / "m.ply.gz"
        path.write_bytes(gzip.compress((tmp_path / "m.ply").read_bytes()))
    mesh = read_surface(path, "cm")
    other = trimesh.load(tmp_path / "m.ply", process=False)  # another reader of the same file
    np.testing.assert_allclose(mesh.vertices_mm, 10 * np.asarray(other.vertices), rtol=1e-12)
    assert np.array_equal(mesh.faces, F) and np.array_equal(mesh.faces, np.asarray(other.faces))
    np.testing.assert_allclose(mesh.normals, np.asarray(m.vertex_normals), atol=1e-5)  # ascii: 6 digits
    write_stl = tmp_path / "m.stl"
    o3d.io.write_triangle_mesh(str(write_stl), m)
    assert read_surface(write_stl).normals is None  # an STL's facet normals are not vertex normals


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_ct_mesh(tmp_path / "missing.stl")
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    with pytest.raises(InputError, match="unsupported"):
        load_ct_mesh(tmp_path / "x.xyz")
    with pytest.raises(InputError, match="units"):
        load_ct_mesh(tmp_path / "x.xyz", "inch")
    (tmp_path / "bad.vtk").write_text("hello\n")
    with pytest.raises(InputError):
        load_ct_mesh(tmp_path / "bad.vtk")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="NaN"):
        load_ct_mesh(tmp_path / "nan.obj")
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(InputError):
        load_ct_mesh(tmp_path / "empty.obj")


@pytest.mark.parametrize("with_normals", [True, False], ids=["normals", "no-normals"])
def test_ct_mesh_ply_is_the_layout_open3d_wrote(tmp_path, with_normals):
    """ct_mesh.ply (ct stage, phantom) kept Open3D's bytes when the one PLY writer replaced it:
    a changed layout would change the input hash of every run made from such a file. Open3D
    (an independent writer) and trimesh read it back unchanged."""
    import trimesh

    from pipeline._o3d import o3d
    from pipeline.ct.mesh_io import save_mesh_ply
    from pipeline.mesh_utils import vertex_normals

    V, F = open_cylinder(sections=24, rings=6)
    V = V + np.random.default_rng(0).normal(size=V.shape) * 0.01  # full float64 mantissas
    N = vertex_normals(V, F) if with_normals else None
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32)))
    if with_normals:
        m.vertex_normals = o3d.utility.Vector3dVector(N)
    assert o3d.io.write_triangle_mesh(str(tmp_path / "o3d.ply"), m, write_ascii=False, write_vertex_normals=with_normals)
    save_mesh_ply(tmp_path / "ours.ply", V, F, N)
    assert (tmp_path / "ours.ply").read_bytes() == (tmp_path / "o3d.ply").read_bytes()
    back = o3d.io.read_triangle_mesh(str(tmp_path / "ours.ply"))
    np.testing.assert_array_equal(np.asarray(back.vertices), V)
    np.testing.assert_array_equal(np.asarray(back.triangles), F)
    if with_normals:
        np.testing.assert_array_equal(np.asarray(back.vertex_normals), N)
    t = trimesh.load(tmp_path / "ours.ply", process=False)
    np.testing.assert_array_equal(np.asarray(t.vertices), V)
