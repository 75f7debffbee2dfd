"""Phantom folder: layout, ground truth round trip, determinism, video, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from pipeline.camera import load_intrinsics
from pipeline.phantom import load_ground_truth, run
from pipeline.phantom.render import make_intrinsics

from .conftest import small_config

LAYOUT = ["video.mp4", "intrinsics.yaml", "mask.png", "ct.nii.gz", "ct_mesh.ply", "phantom.json",
          "ground_truth/poses.json", "ground_truth/depth.npz", "ground_truth/centerline_mm.npy"]


def test_layout_and_ground_truth(tiny_phantom):
    for rel in LAYOUT:
        assert (tiny_phantom / rel).is_file(), rel
    assert not [p for p in tiny_phantom.rglob(".*")], "temporary files left behind"
    gt = load_ground_truth(tiny_phantom)
    cfg = small_config()
    n, w, h = cfg.endoscope.frames, cfg.endoscope.width, cfg.endoscope.height
    assert gt.names == [f"{i:05d}.png" for i in range(n)]
    assert all((tiny_phantom / "frames" / name).is_file() for name in gt.names)
    assert sorted(p.name for p in (tiny_phantom / "frames").iterdir()) == gt.names
    assert gt.T_ct_from_camera.shape == (n, 4, 4) and gt.T_ct_from_camera.dtype == np.float64
    assert np.allclose(gt.T_ct_from_camera[:, 3], [0, 0, 0, 1])
    assert gt.depth_mm.shape == (n, h, w) and gt.depth_mm.dtype == np.float32
    assert gt.valid.dtype == bool and np.all((gt.depth_mm > 0) == gt.valid)
    assert gt.intrinsics == make_intrinsics(cfg.endoscope) == load_intrinsics(tiny_phantom / "intrinsics.yaml")
    assert gt.ct_mesh_path.is_file() and gt.centerline_mm.shape[1] == 3
    mask = cv2.imread(str(tiny_phantom / "mask.png"), cv2.IMREAD_GRAYSCALE)
    assert mask.shape == (h, w) and set(np.unique(mask)) == {0, 255}
    assert not (gt.valid & (mask == 0)[None]).any()
    img = cv2.imread(str(tiny_phantom / "frames" / gt.names[0]))
    assert img.shape == (h, w, 3) and (img[mask == 0] == 0).all()
    info = json.loads((tiny_phantom / "phantom.json").read_text(encoding="utf-8"))
    assert info["seed"] == cfg.seed and info["config"]["seed"] == cfg.seed
    assert info["config"]["endoscope"]["width"] == w and info["config"]["airway"]["target_triangles"] == 20_000
    assert info["ct"]["spacing_mm"] == [0.5, 0.5, 0.5]
    # the camera centres sit on the recorded path length
    steps = np.linalg.norm(np.diff(gt.camera_centres_mm, axis=0), axis=1)
    assert np.isclose(steps.sum(), info["camera_path_length_mm"])


def test_video_has_every_frame(tiny_phantom):
    import imageio_ffmpeg

    gt = load_ground_truth(tiny_phantom)
    reader = imageio_ffmpeg.read_frames(str(tiny_phantom / "video.mp4"))
    meta = next(reader)
    assert tuple(meta["size"]) == (gt.intrinsics.width, gt.intrinsics.height)
    frames = [np.frombuffer(f, np.uint8).reshape(gt.intrinsics.height, gt.intrinsics.width, 3) for f in reader]
    assert len(frames) == len(gt.names)
    png = cv2.cvtColor(cv2.imread(str(tiny_phantom / "frames" / gt.names[-1])), cv2.COLOR_BGR2RGB)
    assert np.abs(frames[-1].astype(int) - png).mean() < 6.0  # H.264 at high quality


def test_deterministic_for_a_seed(tmp_path):
    cfg = small_config()
    cfg.endoscope.frames = 2
    cfg.write_ct = cfg.write_video = False
    a = run(cfg, out_dir=tmp_path / "a")
    b = run(cfg, out_dir=tmp_path / "b")
    cfg.seed += 1
    c = run(cfg, out_dir=tmp_path / "c")
    for name in ("00000.png", "00001.png"):
        assert (a.frames_dir / name).read_bytes() == (b.frames_dir / name).read_bytes()
        assert (a.frames_dir / name).read_bytes() != (c.frames_dir / name).read_bytes()
    ga, gb, gc = (load_ground_truth(r.out_dir) for r in (a, b, c))
    assert np.array_equal(ga.T_ct_from_camera, gb.T_ct_from_camera)
    assert np.array_equal(ga.depth_mm, gb.depth_mm)
    assert not np.allclose(ga.T_ct_from_camera, gc.T_ct_from_camera)


def test_missing_ground_truth_is_an_input_error(tmp_path):
    from pipeline.errors import InputError

    with pytest.raises(InputError, match="poses.json"):
        load_ground_truth(tmp_path)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def test_cli_phantom(tmp_path):
    out = tmp_path / "cli"
    proc = _cli("phantom", "--out", out, "--frames", "3", "--size", "96x80", "--seed", "5", "--fisheye",
                "--set", "phantom.write_ct=false", "--set", "phantom.airway.target_triangles=8000",
                "--set", "phantom.airway.length_mm=60", "--set", "phantom.path.length_mm=6")
    assert proc.returncode == 0, proc.stderr
    gt = load_ground_truth(out)
    assert len(gt.names) == 3 and gt.intrinsics.model == "OPENCV_FISHEYE"
    assert (gt.intrinsics.width, gt.intrinsics.height) == (96, 80)
    info = json.loads((out / "phantom.json").read_text(encoding="utf-8"))
    assert info["seed"] == 5 and info["anatomy"]["n_triangles"] < 9000


@pytest.mark.parametrize("args, message", [
    (("--size", "8x8"), "size"),
    (("--mesh", "does-not-exist.stl"), "not found"),
])
def test_cli_errors_are_one_line(tmp_path, args, message):
    proc = _cli("phantom", "--out", tmp_path / "x", "--frames", "2", *args)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and message in proc.stderr
