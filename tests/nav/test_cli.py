"""``endorecon run --tracker``: bad tracker inputs fail at once (before any stage) with one line, exit 2."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cli import main


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(10):
        w.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    w.release()
    calib = tmp_path / "calib.yaml"
    calib.write_text(yaml.safe_dump({"model": "PINHOLE", "width": 64, "height": 48, "fx": 50.0, "fy": 50.0,
                                     "cx": 31.5, "cy": 23.5, "dist": []}))
    return path, calib


def _csv(tmp_path, rows, header="time_s,x,y,z,qw,qx,qy,qz"):
    path = tmp_path / "poses.csv"
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


def _run(capsys, video, tmp_path, *extra):
    path, calib = video
    code = main(["run", str(path), "--intrinsics", str(calib), "--out", str(tmp_path / "run"), *map(str, extra)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("endorecon: error:"), (code, err)
    assert not (tmp_path / "run" / "frames").exists()  # nothing ran
    return err[0]


def test_malformed_csv(video, tmp_path, capsys):
    csv = _csv(tmp_path, ["0,1,2,3,1,0,0,0", "0.04,1,2,3,1,0"])
    line = _run(capsys, video, tmp_path, "--tracker", csv)
    assert str(csv) in line and "line 3" in line


def test_non_rigid_hand_eye(video, tmp_path, capsys):
    csv = _csv(tmp_path, ["0,1,2,3,1,0,0,0", "0.04,1,2,3,1,0,0,0"])
    he = tmp_path / "he.txt"
    he.write_text("1.1 0 0 0\n0 1.1 0 0\n0 0 1.1 0\n0 0 0 1\n")
    line = _run(capsys, video, tmp_path, "--tracker", csv, "--hand-eye", he)
    assert str(he) in line and "not a rigid transform" in line


def test_timestamps_out_of_range(video, tmp_path, capsys):
    csv = _csv(tmp_path, [f"{1000 + k / 40:.4f},1,2,{k},1,0,0,0" for k in range(40)])
    line = _run(capsys, video, tmp_path, "--tracker", csv, "--set", "tracker.time_offset_s=0")
    assert str(csv) in line and "do not overlap" in line and "tracker.time_offset_s" in line
    frames = _csv(tmp_path, ["50,1,2,3,1,0,0,0", "51,1,2,3,1,0,0,0"], header="frame,x,y,z,qw,qx,qy,qz")
    line = _run(capsys, video, tmp_path, "--tracker", frames)
    assert "do not overlap" in line and "0..9" in line


def test_missing_tracker_file(video, tmp_path, capsys):
    line = _run(capsys, video, tmp_path, "--tracker", tmp_path / "none.csv")
    assert "none.csv" in line
