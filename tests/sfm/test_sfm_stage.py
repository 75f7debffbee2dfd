"""SfM stage on a small phantom (fixed calibration, poses vs truth) and on failure cases."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.camera import load_intrinsics
from pipeline.errors import StageFailed
from pipeline.frames import FramesConfig
from pipeline.frames import run as frames
from pipeline.sfm import SfmConfig
from pipeline.sfm import run as sfm
from tests.conftest import make_small_phantom


@pytest.fixture(scope="module")
def phantom_frames(tmp_path_factory):
    """16 frames of a 160x128 phantom through the frames stage."""
    root = tmp_path_factory.mktemp("sfm_phantom")
    make_small_phantom(root / "ph", seed=5, frames=16, path_length_mm=8.0, size=(160, 128))
    frames(FramesConfig(), source=root / "ph" / "frames", intrinsics=root / "ph" / "intrinsics.yaml",
           out_dir=root / "frames", mask=root / "ph" / "mask.png")
    return root


def test_sfm_on_phantom_recovers_the_path_with_fixed_intrinsics(phantom_frames):
    import pycolmap

    from pipeline.dense.evaluate import centre_alignment
    from pipeline.phantom import load_ground_truth

    root = phantom_frames
    res = sfm(SfmConfig(), frames_dir=root / "frames", out_dir=root / "sfm")
    assert res.registered == res.total == 16 and res.dropped == {}
    # SIFT is plentiful on the phantom (~20 per 1000 valid px): ``auto`` matches with SIFT alone
    assert json.loads(res.summary_path.read_text(encoding="utf-8"))["matching"]["used"] == "sift"
    gt = load_ground_truth(root / "ph")
    T, rms, n = centre_alignment(root / "sfm", gt)
    assert n == 16
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    assert rms <= 0.2 and rms / scale < 0.05 * np.ptp(gt.camera_centres_mm, axis=0).max() / scale
    # the calibrated camera stayed fixed (COLMAP's principal point = OpenCV's + 0.5)
    rec = pycolmap.Reconstruction(str(res.model_dir))
    cam = rec.cameras[next(iter(rec.cameras))]
    intr = load_intrinsics(root / "frames" / "camera.yaml")
    np.testing.assert_allclose(list(cam.params), [intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5], rtol=1e-9)
    # cameras.json: 4x4 cam_from_world and its centre agree
    cams = json.loads(res.cameras_path.read_text(encoding="utf-8"))
    assert cams["registered"] == 16 and cams["units"].startswith("sfm")
    for im in cams["images"]:
        M = np.array(im["cam_from_world"])
        assert M.shape == (4, 4)
        np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(-M[:3, :3].T @ M[:3, 3], im["center"], atol=1e-9)
    assert res.sparse_path.stat().st_size > 0
    assert json.loads(res.summary_path.read_text(encoding="utf-8"))["num_inlier_matches"] > 1000


def test_the_final_robust_bundle_adjustment_keeps_observations_within_its_limit(phantom_frames, tmp_path):
    import pycolmap

    from pipeline.dense.evaluate import centre_alignment
    from pipeline.phantom import load_ground_truth

    root = phantom_frames
    gt = load_ground_truth(root / "ph")
    res = sfm(SfmConfig(final_max_error_px=0.5), frames_dir=root / "frames", out_dir=tmp_path / "sfm")
    fb = json.loads(res.summary_path.read_text(encoding="utf-8"))["final_ba"]
    assert fb["converged"] and fb["observations_dropped"] > 0 and fb["observations"] < fb["before"]["observations"]
    rec = pycolmap.Reconstruction(str(res.model_dir))
    worst = 0.0
    for i in rec.reg_image_ids():
        im = rec.image(i)
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        proj = np.asarray(rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * np.array([o[1] for o in obs])))
        worst = max(worst, float(np.linalg.norm(proj - np.array([o[0] for o in obs]), axis=1).max()))
    assert worst <= 0.5 + 1e-6  # every observation left reprojects within the limit
    off = sfm(SfmConfig(final_ba=False), frames_dir=root / "frames", out_dir=tmp_path / "sfm_off")
    assert json.loads(off.summary_path.read_text(encoding="utf-8"))["final_ba"] is None
    # the refinement does not cost accuracy on the phantom (measured on 40-frame phantoms, 320x256,
    # seeds 0 / 1: textured 0.023 / 0.018 -> 0.019 / 0.011 mm, realistic 0.53 / 0.57 -> 0.45 / 0.46 mm)
    _, rms_on, _ = centre_alignment(tmp_path / "sfm", gt)
    _, rms_off, _ = centre_alignment(tmp_path / "sfm_off", gt)
    assert rms_on <= 1.1 * rms_off, (rms_on, rms_off)


def _smooth_frames(out, n, start=0):
    h, w = 128, 160
    yy, xx = np.mgrid[:h, :w]
    for i in range(n):
        g = (60 + 0.5 * xx + 0.3 * yy + i).astype(np.uint8)
        cv2.imwrite(str(out / f"{start + i:05d}.png"), np.dstack([g] * 3))


def test_textureless_video_fails_with_an_actionable_message(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    _smooth_frames(src, 8)
    calib = tmp_path / "c.yaml"
    calib.write_text("model: PINHOLE\nwidth: 160\nheight: 128\nfx: 100\nfy: 100\ncx: 79.5\ncy: 63.5\ndist: []\n")
    frames(FramesConfig(min_motion_px=0, min_sharpness_ratio=0), source=src, intrinsics=calib, out_dir=tmp_path / "frames")
    with pytest.raises(StageFailed, match=r"\[sfm\].*(textureless|inlier)"):
        sfm(SfmConfig(), frames_dir=tmp_path / "frames", out_dir=tmp_path / "sfm")


def test_dropped_frames_get_reasons_and_the_fraction_is_enforced(phantom_frames, tmp_path):
    import shutil

    # 16 phantom frames followed by 6 texture-less ones
    fdir = tmp_path / "frames"
    shutil.copytree(phantom_frames / "frames", fdir)
    _smooth_frames(fdir / "images", 6, start=100)
    for p in sorted((fdir / "images").glob("001*.png")):
        cv2.imwrite(str(fdir / "masks" / p.name), np.full((128, 160), 255, np.uint8))
    res = sfm(SfmConfig(min_registered_fraction=0.5), frames_dir=fdir, out_dir=tmp_path / "sfm")
    assert res.registered == 16 and res.total == 22
    assert set(res.dropped) == {f"{100 + i:05d}" for i in range(6)}
    assert all(("features" in r) or ("inlier" in r) for r in res.dropped.values())
    with pytest.raises(StageFailed, match="registered 16 of 22"):
        sfm(SfmConfig(min_registered_fraction=0.9), frames_dir=fdir, out_dir=tmp_path / "sfm2")


def test_a_broken_track_gives_fragments_with_their_own_files(phantom_frames, tmp_path):
    """Two unrelated phantom passages in one keyframe folder: two fragments, largest on top."""
    import shutil

    fdir = tmp_path / "frames"
    shutil.copytree(phantom_frames / "frames", fdir)
    other = tmp_path / "other"
    make_small_phantom(other / "ph", seed=11, frames=10, path_length_mm=6.0, size=(160, 128))
    frames(FramesConfig(), source=other / "ph" / "frames", intrinsics=other / "ph" / "intrinsics.yaml",
           out_dir=other / "frames", mask=other / "ph" / "mask.png")
    second = sorted((other / "frames" / "images").glob("*.png"))
    assert len(second) >= 8
    for k, p in enumerate(second):  # after the first passage in name (= time) order
        shutil.copyfile(p, fdir / "images" / f"{200 + k:05d}.png")
        shutil.copyfile(other / "frames" / "masks" / p.name, fdir / "masks" / f"{200 + k:05d}.png")
    total = 16 + len(second)
    # with flow tracks forced on: flow across the cut is smooth and passes the forward-backward
    # check and geometric verification; the patch-correlation check must end the tracks there
    res = sfm(SfmConfig(min_registered_fraction=0.9, matcher="sift+flow"), frames_dir=fdir, out_dir=tmp_path / "sfm")
    summary = json.loads(res.summary_path.read_text(encoding="utf-8"))
    frags = summary["fragments"]
    assert [f["registered"] for f in frags] == [16, len(second)]
    assert res.registered == 16 and summary["registered_in_fragments"] == total == res.total
    first_names = {f"{i:05d}" for i in range(16)}
    assert set(frags[0]["frames"]) == first_names and not first_names & set(frags[1]["frames"])
    for f in frags:
        d = tmp_path / "sfm" / f["path"]
        assert (d / "model" / "images.bin").is_file() and (d / "sparse.ply").stat().st_size > 0
        cams = json.loads((d / "cameras.json").read_text(encoding="utf-8"))
        assert sorted(im["name"] for im in cams["images"]) == f["frames"] and f["points"] > 100
    # the top level is the largest fragment (the single-model layout)
    top = json.loads(res.cameras_path.read_text(encoding="utf-8"))
    assert top["images"] == json.loads((tmp_path / "sfm" / "fragments" / "0" / "cameras.json").read_text())["images"]
    assert all("fragment 1" in res.dropped[n] for n in frags[1]["frames"])
    # a fragment below min_fragment_frames is not kept, and the fraction counts kept fragments only
    with pytest.raises(StageFailed, match=f"registered 16 of {total}"):
        sfm(SfmConfig(min_registered_fraction=0.9, min_fragment_frames=len(second) + 1, matcher="sift+flow"), frames_dir=fdir,
            out_dir=tmp_path / "sfm2")
