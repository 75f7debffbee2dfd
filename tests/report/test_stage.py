"""The report stage end to end on the synthetic tube scene (known signed offsets, known transform)."""

from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.geometry import apply
from pipeline.report import ReportConfig, run
from pipeline.report.ply import read_ply, write_ply
from tests.report.conftest import build_scene
from tests.report.test_files import read_legacy_vtk

CT_FILES = ["aligned_cloud.ply", "aligned_surface.ply", "ct_errormap.vtk", "ct_errormap.vtp", "aligned_cloud.vtp", "errors.csv", "histogram.csv",
            "metrics.json", "report.html", "report.json", "histogram.png", "registration_history.png",
            "coverage_view0.png", "coverage_view1.png", "cloud_error_view0.png", "cloud_error_view1.png",
            "aligned_cloud_distance_colored.ply", "ct_coverage_colored.ply", "ct_error_colored.ply"]


def test_all_files_written(report_ct):
    _, res = report_ct
    for name in CT_FILES:
        assert (res.out_dir / name).is_file(), name
    assert not list(res.out_dir.glob(".*tmp*")), "temporary files left behind"
    assert res.mode == "ct"


def test_aligned_cloud_carries_the_known_signed_distances(scene, report_ct):
    _, res = report_ct
    cloud = read_ply(res.aligned_cloud_ply)
    np.testing.assert_allclose(cloud.vertices, scene.cloud_ct_mm, atol=1e-4)
    np.testing.assert_allclose(cloud.scalars["distance_mm"], scene.offsets_mm, atol=1e-4)
    assert "confidence" in cloud.scalars and cloud.colors is not None
    # normals rotated into the CT frame stay unit length
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-5)


def test_errors_csv(scene, report_ct):
    cfg, res = report_ct
    with open(res.errors_csv) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(scene.offsets_mm)
    d = np.array([float(r["signed_distance_mm"]) for r in rows])
    np.testing.assert_allclose(d, scene.offsets_mm, atol=2e-5)
    closest = np.array([[float(r[f"closest_{a}_mm"]) for a in "xyz"] for r in rows])
    pts = np.array([[float(r[f"{a}_mm"]) for a in "xyz"] for r in rows])
    np.testing.assert_allclose(np.linalg.norm(pts - closest, axis=1), np.abs(scene.offsets_mm), atol=1e-4)
    assert all(0 <= int(r["closest_face"]) < len(scene.tube.faces) for r in rows)
    assert [int(r["inlier"]) for r in rows] == list((np.abs(scene.offsets_mm) <= cfg.inlier_threshold_mm).astype(int))


def test_histogram_csv_counts(scene, report_ct):
    cfg, res = report_ct
    with open(res.histogram_csv) as fh:
        rows = list(csv.DictReader(fh))
    counts = np.array([int(r["count"]) for r in rows])
    assert counts.sum() == len(scene.offsets_mm)
    assert counts[0] == np.sum(scene.offsets_mm < -cfg.max_distance_mm)
    assert counts[-1] == np.sum(scene.offsets_mm > cfg.max_distance_mm)
    assert {r["quantity"] for r in rows} == {"signed_distance_mm"}
    lo = np.array([float(r["bin_lo"]) for r in rows[1:-1]])
    assert lo[0] == pytest.approx(-cfg.max_distance_mm) and np.allclose(np.diff(lo), cfg.histogram_bin_mm)


def test_metrics_json_values(scene, report_ct):
    cfg, res = report_ct
    m = json.loads(res.metrics_json.read_text(encoding="utf-8"))
    d = scene.offsets_mm
    a = np.abs(d)
    assert m["rms_mm"] == pytest.approx(math.sqrt(float(np.sum(d * d)) / len(d)), abs=1e-5)
    assert m["median_mm"] == pytest.approx(float(np.sort(a)[len(a) // 2 - 1: len(a) // 2 + 1].mean()), abs=1e-5)
    assert m["max_mm"] == pytest.approx(7.0, abs=1e-4)
    assert m["inlier_fraction"] == pytest.approx(float(np.mean(a <= cfg.inlier_threshold_mm)))
    assert m["scale"] == pytest.approx(20.0)
    assert m["frame"] == "CT" and m["units"] == "mm" and "lumen" in m["sign_convention"]
    assert set(m["measured"]) >= {"cloud_to_ct", "coverage", "transform"}
    assert m["phantom"] == {"rotation_error_deg": 0.1}  # extra metrics merged
    assert m["registration"]["n_iterations"] == 8
    # coverage: per CT vertex the nearest cloud point (oracle: a k-d tree), area-weighted with trimesh's areas
    cov_ref = np.minimum(cKDTree(scene.cloud_ct_mm).query(scene.tube.vertices)[0], cfg.max_distance_mm)
    vtk = read_legacy_vtk(res.ct_vtk)
    np.testing.assert_allclose(vtk["scalars"]["coverage_distance_mm"], cov_ref, atol=5e-5)  # float32 PLY input
    tm = trimesh.Trimesh(scene.tube.vertices, scene.tube.faces, process=False)
    w = np.zeros(len(tm.vertices))
    for k in range(3):
        np.add.at(w, tm.faces[:, k], tm.area_faces / 3)
    assert m["coverage_percent"] == pytest.approx(100 * w[cov_ref <= cfg.coverage_threshold_mm].sum() / w.sum())
    # camera path length in CT mm = 20 x its length in SfM units
    c = np.array([im["center"] for im in json.loads(scene.cameras.read_text(encoding="utf-8"))["images"]])
    ref = float(np.linalg.norm(np.diff(apply(scene.T, c), axis=0), axis=1).sum())
    assert m["reconstruction"]["camera_path_length_mm"] == pytest.approx(ref)


def test_surface_distances_and_ct_signed_error(report_ct):
    _, res = report_ct
    s = read_ply(res.aligned_surface_ply)
    # inner tube of radius 9.5 inside the 48-gon of circumradius 10: distance between apothem and radius
    apothem = 10 * math.cos(math.pi / 48)
    assert np.all(s.scalars["distance_mm"] > apothem - 9.5 - 1e-4)
    assert np.all(s.scalars["distance_mm"] < 0.5 + 1e-4)
    vtk = read_legacy_vtk(res.ct_vtk)
    err = vtk["scalars"]["signed_error_mm"]
    top = vtk["points"][:, 2] > 5  # no point reaches above z = 0 + 2.5 mm
    assert np.all(np.isnan(err[top])) and np.isfinite(err[~top]).any()


def test_html_is_self_contained(report_ct):
    _, res = report_ct
    page = res.report_html.read_text(encoding="utf-8")
    assert not re.search(r"<script[^>]+src=", page), "external script"
    assert not re.search(r"<link[^>]+href=", page), "external stylesheet"
    assert not re.search(r"<img[^>]+src=\"(?!data:)", page), "external image"
    assert page.count("Plotly.newPlot") >= 3  # 3-D view, histogram, registration history
    assert "data:image/png;base64," in page


def test_reconstruction_only_report(report_noct):
    _, res = report_noct
    assert res.mode == "reconstruction_only"
    m = json.loads(res.metrics_json.read_text(encoding="utf-8"))
    assert m["mode"] == "reconstruction_only" and m["histogram"]["quantity"] == "confidence"
    assert m["reconstruction"]["n_points"] == 3000 and m["reconstruction"]["n_cameras"] == 12
    assert not (res.out_dir / "errors.csv").exists()
    for name in ["report.html", "histogram.csv", "histogram.png", "cloud_view0.png", "surface_view0.png"]:
        assert (res.out_dir / name).is_file(), name


def test_without_registration_the_cloud_is_taken_in_ct_mm(tmp_path, scene):
    write_ply(tmp_path / "cloud_ct.ply", scene.cloud_ct_mm[:300])
    res = run(ReportConfig(png_views=1, png_size_px=200), out_dir=tmp_path / "out", cloud=tmp_path / "cloud_ct.ply",
              ct_mesh=scene.ct)
    cloud = read_ply(res.aligned_cloud_ply)
    np.testing.assert_allclose(cloud.scalars["distance_mm"], scene.offsets_mm[:300], atol=1e-4)
    assert json.loads(res.metrics_json.read_text(encoding="utf-8"))["scale"] == 1.0


def test_bad_inputs(tmp_path, scene):
    cfg = ReportConfig(png_views=1, png_size_px=200)
    with pytest.raises(InputError, match="not found"):
        run(cfg, out_dir=tmp_path, cloud=tmp_path / "nope.ply", ct_mesh=scene.ct)
    (tmp_path / "reg.json").write_text(json.dumps({"T_ct_from_cloud": [[1, 0, 0], [0, 1, 0]]}))
    with pytest.raises(InputError, match="T_ct_from_cloud"):
        run(cfg, out_dir=tmp_path, cloud=scene.cloud, ct_mesh=scene.ct, registration=tmp_path / "reg.json")
    write_ply(tmp_path / "pts.ply", np.zeros((4, 3)))
    with pytest.raises(InputError, match="no triangles"):
        run(cfg, out_dir=tmp_path, cloud=scene.cloud, ct_mesh=tmp_path / "pts.ply")
    assert not (tmp_path / "report.html").exists()


def test_cli_errormap(tmp_path, scene, capsys):
    import argparse

    from pipeline.config import Config
    from pipeline.cli import report as cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    small = build_scene(tmp_path / "s", n_points=200)
    args = p.parse_args([str(small.cloud), "--ct", str(small.ct), "--registration", str(small.registration),
                         "--cameras", str(small.cameras), "--out", str(tmp_path / "out"), "--max-distance", "4"])
    cfg = Config()
    cfg.report.png_views, cfg.report.png_size_px = 1, 200
    assert cli.main(args, cfg) == 0
    out = capsys.readouterr().out
    assert "RMS" in out and "report.html" in out
    assert json.loads((tmp_path / "out" / "metrics.json").read_text(encoding="utf-8"))["max_distance_mm"] == 4.0


def test_failed_registration_is_flagged(tmp_path):
    small = build_scene(tmp_path / "s", n_points=200)
    reg = json.loads(small.registration.read_text(encoding="utf-8"))
    reg.update(success=False, failure_reason="inlier fraction 0.10 < 0.3")
    (tmp_path / "reg.json").write_text(json.dumps(reg))
    res = run(ReportConfig(png_views=1, png_size_px=200), out_dir=tmp_path / "out", cloud=small.cloud,
              ct_mesh=small.ct, registration=tmp_path / "reg.json")
    m = json.loads(res.metrics_json.read_text(encoding="utf-8"))
    assert m["registration_success"] is False and m["registration"]["failure_reason"].startswith("inlier")
    assert "REGISTRATION FAILED (inlier fraction 0.10" in res.report_html.read_text(encoding="utf-8")


@pytest.mark.parametrize("with_cameras", [True, False])
def test_reconstruction_only_plain_cloud_is_coloured_by_depth(tmp_path, scene, with_cameras):
    write_ply(tmp_path / "plain.ply", read_ply(scene.cloud).vertices[:400])
    res = run(ReportConfig(png_views=1, png_size_px=200), out_dir=tmp_path / "out", cloud=tmp_path / "plain.ply",
              cameras=scene.cameras if with_cameras else None)
    m = json.loads(res.metrics_json.read_text(encoding="utf-8"))
    assert m["histogram"]["quantity"] == ("depth_to_nearest_camera" if with_cameras else "distance_to_centroid")
    assert m["reconstruction"]["has_colors"] is False
    with open(res.histogram_csv) as fh:
        assert sum(int(r["count"]) for r in csv.DictReader(fh)) == 400


def test_same_inputs_same_outputs(tmp_path):
    small = build_scene(tmp_path / "s", n_points=300)
    cfg = ReportConfig(png_views=1, png_size_px=200, html_max_points=100)
    outs = [run(cfg, out_dir=tmp_path / f"o{i}", cloud=small.cloud, ct_mesh=small.ct, registration=small.registration,
                cameras=small.cameras) for i in range(2)]
    for name in ("metrics.json", "aligned_cloud.ply", "ct_errormap.vtk", "errors.csv", "histogram.csv", "report.html"):
        assert (outs[0].out_dir / name).read_bytes() == (outs[1].out_dir / name).read_bytes(), name
