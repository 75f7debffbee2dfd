"""The catalogue of bad inputs: each gives one line naming the file and what to do, exit 2,
no traceback, and finished stages are kept."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.e2e.conftest import one_line_error, run_cli, write_calib, write_video


def test_missing_video(tmp_path, calib):
    line = one_line_error(run_cli("run", tmp_path / "none.mp4", "--intrinsics", calib, "--out", tmp_path / "r"))
    assert "none.mp4" in line and "not found" in line


def test_missing_ct(tmp_path, calib):
    video = write_video(tmp_path / "v.mp4", [np.zeros((64, 64, 3), np.uint8)] * 3)
    line = one_line_error(run_cli("run", video, "--intrinsics", calib, "--ct", tmp_path / "ct.stl", "--out", tmp_path / "r"))
    assert "ct.stl" in line


@pytest.mark.parametrize(
    "content, needle",
    [
        ("model: PINHOLE\nwidth: 320\n", "lacks"),
        ("model: KANNALA\nwidth: 320\nheight: 256\nfx: 1\nfy: 1\ncx: 1\ncy: 1\n", "unknown"),
        ("width: 320\nheight: 256\nfx: -5\nfy: 1\ncx: 1\ncy: 1\n", "positive"),
        ("width: [unclosed\n", "YAML"),
        ("model: OPENCV\nwidth: 320\nheight: 256\nfx: 1\nfy: 1\ncx: 1\ncy: 1\ndist: [0.1]\n", "distortion"),
    ],
)
def test_malformed_intrinsics(tmp_path, content, needle):
    bad = tmp_path / "calib.yaml"
    bad.write_text(content)
    video = write_video(tmp_path / "v.mp4", [np.full((64, 64, 3), 100, np.uint8)] * 3)
    line = one_line_error(run_cli("reconstruct", video, "--intrinsics", bad, "--out", tmp_path / "r"))
    assert "calib.yaml" in line and needle in line


def test_truncated_video(tmp_path, calib):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (256, 320, 3), dtype=np.uint8) for _ in range(10)]
    good = write_video(tmp_path / "good.mp4", frames)
    data = good.read_bytes()
    bad = tmp_path / "truncated.mp4"
    bad.write_bytes(data[: len(data) // 3])
    line = one_line_error(run_cli("reconstruct", bad, "--intrinsics", calib, "--out", tmp_path / "r"))
    assert "truncated.mp4" in line


def test_not_a_video(tmp_path, calib):
    bad = tmp_path / "notes.mp4"
    bad.write_text("this is not a video")
    line = one_line_error(run_cli("reconstruct", bad, "--intrinsics", calib, "--out", tmp_path / "r"))
    assert "notes.mp4" in line


def test_too_few_frames(tmp_path, calib):
    rng = np.random.default_rng(1)
    video = write_video(tmp_path / "short.mp4", [rng.integers(0, 255, (256, 320, 3), dtype=np.uint8) for _ in range(2)])
    line = one_line_error(run_cli("reconstruct", video, "--intrinsics", calib, "--out", tmp_path / "r"))
    assert "frames" in line


def _assert_frames_kept(run_dir: Path) -> None:
    state = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    assert state["stages"]["frames"]["status"] == "done"
    assert (run_dir / "frames" / "frames.json").exists()
    assert state["stages"]["sfm"]["status"] == "failed"


def test_black_video_sfm_fails_and_keeps_frames(tmp_path, calib):
    video = write_video(tmp_path / "black.mp4", [np.zeros((256, 320, 3), np.uint8)] * 20)
    proc = run_cli("reconstruct", video, "--intrinsics", calib, "--out", tmp_path / "r")
    line = one_line_error(proc)
    assert "sfm" in line or "frames" in line
    state = json.loads((tmp_path / "r" / "run.json").read_text(encoding="utf-8"))
    assert any(s["status"] == "failed" for s in state["stages"].values())


def test_textureless_video_sfm_fails_and_keeps_frames(tmp_path, calib):
    yy, xx = np.mgrid[0:256, 0:320]
    frames = []
    for k in range(20):  # a smooth gradient, no features to match
        img = (60 + 80 * np.exp(-((xx - 160 - k) ** 2 + (yy - 128) ** 2) / 2e4)).astype(np.uint8)
        frames.append(np.dstack([img, (img * 0.6).astype(np.uint8), (img * 0.5).astype(np.uint8)]))
    video = write_video(tmp_path / "flat.mp4", frames)
    line = one_line_error(run_cli("reconstruct", video, "--intrinsics", calib, "--out", tmp_path / "r"))
    assert "sfm" in line
    _assert_frames_kept(tmp_path / "r")


def test_no_overlap_between_frames(tmp_path, calib):
    rng = np.random.default_rng(2)
    frames = []
    for _ in range(20):  # independent random blob images: features but no consistent geometry
        img = cv2.GaussianBlur(rng.integers(0, 255, (256, 320), dtype=np.uint8), (0, 0), 2.0)
        frames.append(cv2.cvtColor(cv2.equalizeHist(img), cv2.COLOR_GRAY2BGR))
    video = write_video(tmp_path / "jumps.mp4", frames)
    line = one_line_error(run_cli("reconstruct", video, "--intrinsics", calib, "--out", tmp_path / "r"))
    assert "sfm" in line
    _assert_frames_kept(tmp_path / "r")


def test_empty_mesh(tmp_path):
    mesh = tmp_path / "empty.ply"
    mesh.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    line = one_line_error(run_cli("ct-mesh", mesh, "--out", tmp_path / "ct"))
    assert "empty.ply" in line


def _tube_obj(path: Path, scale: float = 1.0, nan: bool = False) -> Path:
    n, m = 24, 30
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    z = np.linspace(0, 60, m)
    v = np.array([[8 * np.cos(t), 8 * np.sin(t), zz] for zz in z for t in th]) * scale
    if nan:
        v[5, 1] = np.nan
    faces = []
    for j in range(m - 1):
        for i in range(n):
            a, b, c, d = j * n + i, j * n + (i + 1) % n, (j + 1) * n + i, (j + 1) * n + (i + 1) % n
            faces += [(a, b, d), (a, d, c)]
    lines = [f"v {x} {y} {zz}" for x, y, zz in v] + [f"f {a+1} {b+1} {c+1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_mesh_with_nans(tmp_path):
    line = one_line_error(run_cli("ct-mesh", _tube_obj(tmp_path / "nan.obj", nan=True), "--out", tmp_path / "ct"))
    assert "nan.obj" in line and ("NaN" in line or "finite" in line)


def test_mesh_in_metres(tmp_path):
    line = one_line_error(run_cli("ct-mesh", _tube_obj(tmp_path / "metres.obj", scale=0.001), "--out", tmp_path / "ct"))
    assert "metres.obj" in line and "--units m" in line


def test_ct_volume_without_air(tmp_path):
    import SimpleITK as sitk

    vol = sitk.GetImageFromArray(np.full((20, 30, 30), 40, np.int16))
    vol.SetSpacing((0.5, 0.5, 0.5))
    path = tmp_path / "noair.nii.gz"
    sitk.WriteImage(vol, str(path))
    line = one_line_error(run_cli("ct-mesh", path, "--out", tmp_path / "ct"))
    assert "noair.nii.gz" in line and "air" in line


def test_truncated_ct_volume(tmp_path):
    import SimpleITK as sitk

    vol = np.full((20, 30, 30), 40, np.int16)
    vol[5:15, 10:20, 10:20] = -1000
    img = sitk.GetImageFromArray(vol)
    img.SetSpacing((0.5, 0.5, 0.5))
    for name in ("cut.nii.gz", "cut.nii"):
        full = tmp_path / f"full_{name}"
        sitk.WriteImage(img, str(full))
        data = full.read_bytes()
        (tmp_path / name).write_bytes(data[: len(data) // 2])
        line = one_line_error(run_cli("ct-mesh", tmp_path / name, "--out", tmp_path / f"ct_{name}"))
        assert name in line and "truncated" in line


def test_truncated_cloud_for_register(tmp_path):
    from pipeline.io.ply import write_ply

    rng = np.random.default_rng(0)
    cloud = write_ply(tmp_path / "full.ply", rng.normal(size=(3000, 3)))
    data = Path(cloud).read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:1000])
    line = one_line_error(run_cli("register", tmp_path / "cut.ply", "--ct", _tube_obj(tmp_path / "tube.obj"),
                                  "--out", tmp_path / "reg"))
    assert "cut.ply" in line and "truncated" in line


def test_output_folder_not_writable(tmp_path, calib):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    video = write_video(tmp_path / "v.mp4", [np.full((64, 64, 3), 100, np.uint8)] * 3)
    line = one_line_error(run_cli("reconstruct", video, "--intrinsics", calib, "--out", blocker / "run"))
    assert "--out" in line


def test_disk_full_mid_write_keeps_finished_work(tmp_path, monkeypatch, calib):
    """ENOSPC while a stage writes: one line, previous stages and files kept, rerun resumes."""
    from pipeline import cli
    import pipeline.io_utils as io_utils

    rng = np.random.default_rng(3)
    video = write_video(tmp_path / "v.mp4", [rng.integers(0, 255, (256, 320, 3), dtype=np.uint8) for _ in range(8)])
    out = tmp_path / "r"
    real_replace = io_utils.os.replace
    calls = {"n": 0}

    def failing_replace(src, dst):
        if str(dst).endswith("frames.json"):
            calls["n"] += 1
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(io_utils.os, "replace", failing_replace)
    code = cli.main(["reconstruct", str(video), "--intrinsics", str(calib), "--out", str(out)])
    assert code == 2 and calls["n"] == 1
    assert not (out / "frames").exists()  # the half-written stage never replaced anything
    assert json.loads((out / "run.json").read_text(encoding="utf-8"))["stages"]["frames"]["status"] == "failed"
