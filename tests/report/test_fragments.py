"""The CT report of a run with several SfM fragments (synthetic tube, exact signed offsets)."""

from __future__ import annotations

import json

import numpy as np

from pipeline.report import ReportConfig, run
from pipeline.report.ply import write_ply
from pipeline.report.stage import fragment_colour
from tests.report.conftest import build_scene


def test_fragments_listed_measured_and_coloured(tmp_path):
    main = build_scene(tmp_path / "a", n_points=1500, seed=0)  # fragment 0: the z < 0 half
    other = build_scene(tmp_path / "b", n_points=1200, seed=1)
    # fragment 1 covers the other half (the tube is symmetric in z, its normals have no z part),
    # as the register stage writes it: aligned_cloud.ply in CT mm
    pts1 = other.cloud_ct_mm * [1, 1, -1]
    reg_dir = tmp_path / "register"
    (reg_dir / "fragments" / "1").mkdir(parents=True)
    write_ply(reg_dir / "fragments" / "1" / "aligned_cloud.ply", pts1)
    reg = json.loads(main.registration.read_text(encoding="utf-8"))
    T1 = np.diag([5.0, 5.0, 5.0, 1.0])  # its own scale (only shown: the aligned cloud is given)
    reason = "ambiguous: a pose more than 1 mm away fits within 0% of the best"
    reg["fragments"] = [
        {"id": 0, "path": ".", "frames": 12, "points": 1500, "cameras": 12, "status": "registered", "success": True,
         "scale": 20.0, "rms_mm": 0.9, "failure_reason": "", "T_ct_from_cloud": reg["T_ct_from_cloud"]},
        {"id": 1, "path": "fragments/1", "frames": 9, "points": 1200, "cameras": 9, "status": "registered",
         "success": True, "scale": 5.0, "rms_mm": 0.8, "failure_reason": "", "T_ct_from_cloud": T1.tolist()},
        {"id": 2, "path": "fragments/2", "frames": 6, "points": 900, "cameras": 6, "status": "failed",
         "success": False, "scale": 3.1, "rms_mm": 0.2, "failure_reason": reason, "T_ct_from_cloud": np.eye(4).tolist()},
    ]
    reg["placement"] = [{"fragments": [0, 1], "keyframes_between": 4, "gap_mm": 31.0, "expected_gap_mm": 4.0,
                         "consistent": False}]
    (reg_dir / "registration.json").write_text(json.dumps(reg))
    cfg = ReportConfig(png_views=1, png_size_px=200)
    res = run(cfg, out_dir=tmp_path / "out", cloud=main.cloud, ct_mesh=main.ct, registration=reg_dir / "registration.json",
              cameras=main.cameras)
    m = json.loads(res.metrics_json.read_text(encoding="utf-8"))
    assert m["fragments_registered"] == "2 of 3"
    rows = {r["id"]: r for r in m["fragments"]}
    # each registered fragment's own distances to the CT: the offsets it was built with
    for fid, scene in ((0, main), (1, other)):
        assert abs(rows[fid]["cloud_to_ct"]["median_mm"] - np.median(np.abs(scene.offsets_mm))) < 0.02
    assert rows[1]["scale"] == 5.0 and rows[2]["failure_reason"] == reason and "cloud_to_ct" not in rows[2]
    # the headline numbers stay fragment 0's; the merged ones count both halves
    assert m["median_mm"] == rows[0]["cloud_to_ct"]["median_mm"]
    merged = m["merged"]
    assert merged["fragments"] == [0, 1] and merged["points"] == 1500 + 1200
    assert merged["coverage_percent"] > m["coverage_percent"] + 20
    page = res.report_html.read_text(encoding="utf-8")
    assert "SfM fragments" in page and "fragments registered: 2 of 3" in page
    assert '"name":"fragment 0: 12 frames, scale 20"' in page and '"name":"fragment 1: 9 frames, scale 5"' in page
    assert fragment_colour(0) in page and fragment_colour(1) in page
    assert m["placement"] == reg["placement"] and "31.0 mm apart" in page and "INCONSISTENT" in page
    assert '"name":"fragment 2:' not in page and reason.replace("'", "&#x27;")[:30] in page


def test_one_model_has_no_fragment_section(tmp_path):
    s = build_scene(tmp_path / "s", n_points=300)
    reg = json.loads(s.registration.read_text(encoding="utf-8"))
    reg["fragments"] = [{"id": 0, "path": ".", "frames": 12, "success": True, "scale": 20.0,
                         "T_ct_from_cloud": reg["T_ct_from_cloud"]}]
    (tmp_path / "reg.json").write_text(json.dumps(reg))
    res = run(ReportConfig(png_views=1, png_size_px=200), out_dir=tmp_path / "out", cloud=s.cloud, ct_mesh=s.ct,
              registration=tmp_path / "reg.json")
    m = json.loads(res.metrics_json.read_text(encoding="utf-8"))
    assert "fragments" not in m and "SfM fragments" not in res.report_html.read_text(encoding="utf-8")
