"""End to end on the real sinus frames (../shared/data/sinus-seq35): registration and a dense
cloud that reprojects inside the endoscope's field of view."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "sinus-seq35"

pytestmark = pytest.mark.skipif(not (DATA / "camera_intrinsics_per_view").is_file(),
                                reason=f"real sinus frames not found at {DATA} (shared test data)")


@pytest.fixture(scope="module")
def sinus_run(tmp_path_factory):
    from pipeline.dense import DenseConfig
    from pipeline.dense import run as dense
    from pipeline.frames import FramesConfig
    from pipeline.frames import run as frames
    from pipeline.sfm import SfmConfig
    from pipeline.sfm import run as sfm

    root = tmp_path_factory.mktemp("sinus")
    fx, fy, cx, cy = (float(v) for v in (DATA / "camera_intrinsics_per_view").read_text(encoding="utf-8").split()[:4])
    calib = root / "calib.yaml"
    calib.write_text(f"model: PINHOLE\nwidth: 1920\nheight: 1080\nfx: {fx}\nfy: {fy}\ncx: {cx}\ncy: {cy}\ndist: []\n")
    frames(FramesConfig(max_size_px=480), source=DATA, intrinsics=calib, out_dir=root / "frames",
           mask=DATA / "undistorted_mask.bmp")
    s = sfm(SfmConfig(), frames_dir=root / "frames", out_dir=root / "sfm")
    d = dense(DenseConfig(), frames_dir=root / "frames", sfm_dir=root / "sfm", out_dir=root / "dense")
    return root, s, d


def test_at_least_33_of_35_frames_register(sinus_run):
    _, s, _ = sinus_run
    assert s.total == 35
    assert s.registered >= 33


def test_dense_cloud_reprojects_inside_the_field_of_view(sinus_run):
    import pycolmap

    from pipeline._o3d import o3d

    root, _, d = sinus_run
    assert d.num_points >= 5000
    X = np.asarray(o3d.io.read_point_cloud(str(d.cloud_path)).points)
    rec = pycolmap.Reconstruction(str(root / "sfm" / "model"))
    cam = rec.cameras[next(iter(rec.cameras))]
    mask = cv2.imread(str(DATA / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.resize(mask, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST) > 127
    K = np.asarray(cam.calibration_matrix())
    inside_any = np.zeros(len(X), bool)
    seen_any = np.zeros(len(X), bool)
    for i in rec.reg_image_ids():
        M = np.asarray(rec.image(i).cam_from_world().matrix())
        Xc = X @ M[:, :3].T + M[:, 3]
        front = Xc[:, 2] > 0
        uv = Xc @ K.T
        u = uv[:, 0] / np.where(front, uv[:, 2], 1)
        v = uv[:, 1] / np.where(front, uv[:, 2], 1)
        iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)  # COLMAP: pixel i covers [i, i+1)
        inimg = front & (iu >= 0) & (iv >= 0) & (iu < cam.width) & (iv < cam.height)
        seen_any |= inimg
        ok = np.zeros(len(X), bool)
        ok[inimg] = mask[iv[inimg], iu[inimg]]
        inside_any |= ok
    assert seen_any.mean() > 0.999
    assert inside_any.mean() > 0.99
