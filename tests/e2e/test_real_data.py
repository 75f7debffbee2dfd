"""End to end on real data: the sinus frames without CT, and a phantom made from the real
CT-derived airway registered from the automatic initialisation."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from pipeline.report.html import HIST_BOX, VIEW3D_BOX
from tests.conftest import shared_path
from tests.e2e.conftest import run_cli
from tests.report.test_html_chromium import HIST_INSET, _is_drawn, drawn, screenshot


def test_sinus_frames_without_ct(tmp_path):
    data = shared_path("sinus-seq35")
    fx, fy, cx, cy = (float(v) for v in (data / "camera_intrinsics_per_view").read_text(encoding="utf-8").split())
    calib = tmp_path / "calib.yaml"
    calib.write_text(yaml.safe_dump({"model": "PINHOLE", "width": 1920, "height": 1080, "fx": fx, "fy": fy,
                                     "cx": cx, "cy": cy, "dist": []}))
    out = tmp_path / "run"
    proc = run_cli("run", data, "--intrinsics", calib, "--mask", data / "undistorted_mask.bmp", "--out", out, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    state = json.loads((out / "run.json").read_text(encoding="utf-8"))["stages"]
    assert set(state) == {"frames", "sfm", "dense", "report"}
    assert state["sfm"]["summary"]["registered"] >= 33
    metrics = json.loads((out / "report" / "metrics.json").read_text(encoding="utf-8"))
    assert metrics.get("mode", metrics.get("reconstruction", {}).get("mode", "reconstruction_only")) == "reconstruction_only"
    html = out / "report" / "report.html"
    assert html.stat().st_size > 100_000
    for attempt in range(3):  # software WebGL on a loaded machine may need a second try
        img = screenshot(html, tmp_path / f"sinus{attempt}.png", tmp_path)  # skips without chromium
        if _is_drawn(img, VIEW3D_BOX):
            break
    assert _is_drawn(img, VIEW3D_BOX), f"3-D view blank: {drawn(img, VIEW3D_BOX)}"
    assert _is_drawn(img, HIST_BOX, HIST_INSET), f"histogram blank: {drawn(img, HIST_BOX, HIST_INSET)}"


def test_real_airway_phantom_registered_from_automatic_init(tmp_path):
    data = shared_path("upper-airway-pd01")
    ph = tmp_path / "phantom"
    mesh = [a for name in ("pharynx", "larynx", "trachea") for a in ("--mesh", data / f"{name}.stl.gz")]
    # 45 mm in, the view takes in the larynx: on the default path (10 mm in, pharynx only) the
    # verdict's predicted deformation error sits on its 0.8 mm limit (0.795-0.801 mm over reruns,
    # flipping with the dense stage's last-bit jitter), which would make this test a coin toss
    proc = run_cli("phantom", "--out", ph, *mesh, "--units", "cm", "--frames", "40",
                   "--set", "phantom.path.start_mm=45", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "run"
    proc = run_cli("run", ph / "video.mp4", "--intrinsics", ph / "intrinsics.yaml", "--mask", ph / "mask.png",
                   "--ct", ph / "ct_mesh.ply", "--ground-truth", ph, "--out", out, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ev = json.loads((out / "evaluate" / "evaluate.json").read_text(encoding="utf-8"))
    assert ev["median_abs_distance_to_truth_mm"] <= 0.15
    assert ev["camera_centre_rms_mm"] <= 0.3
    reg = json.loads((out / "register" / "registration.json").read_text(encoding="utf-8"))
    assert reg["success"] is True
