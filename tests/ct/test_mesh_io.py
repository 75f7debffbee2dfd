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
