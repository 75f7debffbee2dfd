"""``report --ct`` (alias ``errormap``) reads the CT mesh as ``ct`` and ``register`` do: any format the
one mesh reader takes, with the same unit and sanity checks, and the same error map whatever the format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.io.ply import read_ply
from tests.report.conftest import build_scene, make_tube

#: a fast report: one view per PNG, small images
FAST = ["--set", "report.png_views=1", "--set", "report.png_size_px=200"]


@pytest.fixture(scope="module")
def airway(tmp_path_factory):
    """The tube airway as another tool writes it (trimesh's STL and OBJ writers, winding into the
    lumen), the ``ct`` stage's ``ct_mesh.ply`` made from the STL, and a cloud at known offsets."""
    import trimesh

    root = tmp_path_factory.mktemp("ct_formats")
    scene = build_scene(root / "scene", n_points=1500)
    tube = make_tube()
    mesh = trimesh.Trimesh(tube.vertices, tube.faces[:, [0, 2, 1]], process=False)  # faces into the lumen
    mesh.export(root / "airway.stl")
    mesh.export(root / "airway.obj")
    metres = trimesh.Trimesh(tube.vertices * 1e-3, tube.faces[:, [0, 2, 1]], process=False)
    metres.export(root / "airway_m.obj")
    assert main(["-q", "ct", str(root / "airway.stl"), "--out", str(root / "ct")]) == 0
    return root, scene


def _errormap(root: Path, scene, ct: Path, name: str, *extra: str) -> Path:
    out = root / name
    code = main(["-q", "errormap", str(scene.cloud), "--ct", str(ct), "--registration", str(scene.registration),
                 "--out", str(out), *extra, *FAST])
    assert code == 0
    return out


def _map(out: Path) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """metrics.json, the cloud's signed distances (cloud order), the CT vertices and their coverage."""
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    cloud = read_ply(out / "aligned_cloud.ply")
    ct = read_ply(out / "ct_coverage_colored.ply")
    return metrics, cloud.scalars["distance_mm"], ct.vertices, ct.scalars["coverage_distance_mm"]


@pytest.fixture(scope="module")
def ply_map(airway):
    """The error map against the ct stage's ``ct_mesh.ply``: the reference."""
    root, scene = airway
    return _map(_errormap(root, scene, root / "ct" / "ct_mesh.ply", "from_ply"))


@pytest.mark.parametrize("fmt, extra", [("stl", []), ("obj", []), ("m.obj", ["--units", "m"])],
                         ids=["stl", "obj", "obj-in-metres"])
def test_errormap_takes_stl_and_obj_with_the_same_map_as_the_ply(airway, ply_map, fmt, extra):
    root, scene = airway
    ref = ply_map
    got = _map(_errormap(root, scene, root / f"airway{'_' if fmt.startswith('m.') else '.'}{fmt}", f"from_{fmt}", *extra))
    # the files' precision: STL float32 (~2e-6 mm at 30 mm), OBJ 8 decimals (1e-5 mm when in metres)
    tol_mm = 2e-5
    for key in ("median_mm", "rms_mm", "p95_mm", "max_mm"):
        assert got[0][key] == pytest.approx(ref[0][key], abs=tol_mm), key
    for key in ("inlier_fraction", "coverage_percent"):
        assert got[0][key] == pytest.approx(ref[0][key], rel=1e-9), key
    np.testing.assert_allclose(got[1], ref[1], atol=tol_mm)  # every point's signed distance
    # the CT map: the same vertices (an STL's per-triangle corners merged, as the ct stage merges them)
    assert got[2].shape == ref[2].shape
    np.testing.assert_allclose(got[2], ref[2], atol=tol_mm)
    np.testing.assert_allclose(got[3], ref[3], atol=tol_mm)
    # and the right map: the points' distances are the offsets the scene was built with
    ok = np.abs(scene.offsets_mm) <= 1.5  # not the few placed beyond the wall's neighbourhood
    assert np.median(np.abs(got[1][ok] - scene.offsets_mm[ok])) < 1e-3


@pytest.mark.parametrize("content, expect", [
    (b"solid airway\nfacet normal 0 0 1\n outer loop\n vertex 1 2\nendsolid\n", "no triangles"),
    (b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN"),
], ids=["truncated-stl", "nan-obj"])
def test_bad_ct_mesh_is_one_line_exit_2(airway, tmp_path, capsys, content, expect):
    root, scene = airway
    bad = tmp_path / ("bad.stl" if content.startswith(b"solid") else "bad.obj")
    bad.write_bytes(content)
    capsys.readouterr()
    assert main(["errormap", str(scene.cloud), "--ct", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("endorecon: error: ") and bad.name in err[0] and expect in err[0], err
    assert not (tmp_path / "o" / "report.html").exists()


def test_ct_mesh_in_the_wrong_units_is_one_line_exit_2(airway, tmp_path, capsys):
    root, scene = airway
    capsys.readouterr()
    assert main(["errormap", str(scene.cloud), "--ct", str(root / "airway_m.obj"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "airway_m.obj" in err[0] and "--units m" in err[0], err
