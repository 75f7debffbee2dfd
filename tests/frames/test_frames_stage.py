"""Frames stage: sharpness, field of view, specular masks, selection, undistortion, run()."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from pipeline.camera import Intrinsics, load_intrinsics
from pipeline.errors import InputError
from pipeline.frames import FramesConfig, run
from pipeline.frames.stage import Undistorter, detect_fov_mask, select_keyframes, sharpness, specular_mask


def texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (2, 5, 11):
        n = rng.standard_normal((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / (img.max() - img.min())
    return (40 + 180 * img).astype(np.uint8)


def endoscope_frame(h=120, w=160, shift=0, seed=0) -> np.ndarray:
    """Textured reddish frame inside a circular field of view with a dark lumen in the middle."""
    t = np.roll(texture(h, w, seed), shift, axis=1)
    bgr = np.dstack([t * 0.4, t * 0.5, t]).astype(np.uint8)
    yy, xx = np.mgrid[:h, :w]
    r = np.hypot(xx - w / 2, yy - h / 2)
    bgr[r > 0.48 * h * 1.25] = 0
    bgr[r < 8] = (bgr[r < 8] * 0.05).astype(np.uint8)  # dark lumen, not connected to the border
    return bgr


def write_calib(path, **kw):
    data = {"model": "PINHOLE", "width": 160, "height": 120, "fx": 100.0, "fy": 100.0, "cx": 79.5, "cy": 59.5, "dist": []}
    data.update(kw)
    path.write_text(yaml.safe_dump(data))
    return path


def test_sharpness_drops_with_blur():
    img = texture(120, 160)
    blurred = cv2.GaussianBlur(img, (0, 0), 2.0)
    assert sharpness(blurred) < 0.3 * sharpness(img)
    mask = np.zeros_like(img, bool)
    mask[30:90, 40:120] = True
    assert sharpness(img, mask) > 0


def test_fov_detection_matches_the_circle_and_keeps_the_lumen():
    frame = endoscope_frame()
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.float32)
    h, w = gray.shape
    yy, xx = np.mgrid[:h, :w]
    truth = np.hypot(xx - w / 2, yy - h / 2) <= 0.48 * h * 1.25
    fov = detect_fov_mask(gray, 20.0)
    iou = (fov & truth).sum() / (fov | truth).sum()
    assert iou > 0.97
    assert fov[h // 2, w // 2]  # the dark lumen stays inside
    assert detect_fov_mask(np.full((50, 60), 120, np.float32)).all()  # no border: whole image


def test_specular_mask_finds_white_blobs_not_bright_red():
    bgr = np.dstack([np.full((80, 80), 60), np.full((80, 80), 70), np.full((80, 80), 200)]).astype(np.uint8)
    bgr[20:26, 20:26] = 250  # white highlight
    bgr[50:60, 50:60] = (40, 40, 255)  # saturated bright red tissue
    m = specular_mask(bgr, dilate_px=2)
    assert m[20:26, 20:26].all() and m[18, 22]  # dilated
    assert not m[50:60, 50:60].any()
    assert m.sum() < 150


def test_select_keyframes_drops_blur_and_standstill_and_spreads():
    cfg = FramesConfig(max_frames=0, min_sharpness_ratio=0.5, min_motion_px=0.5)
    sharp = np.full(20, 100.0)
    sharp[7] = 10.0  # blurred
    motion = np.full(20, 1.0)
    motion[12] = 0.01  # standstill: frame 12 = frame 11
    keep, dropped = select_keyframes(sharp, motion, cfg)
    assert 7 not in keep and "blurred" in dropped[7]
    assert 12 not in keep and "no motion" in dropped[12]
    cfg = FramesConfig(max_frames=5, min_sharpness_ratio=0.0, min_motion_px=0.0)
    keep, _ = select_keyframes(np.full(50, 1.0), np.full(50, 1.0), cfg)
    assert len(keep) == 5
    gaps = np.diff(keep)
    assert gaps.min() >= 8 and gaps.max() <= 12  # evenly along the motion
    keep, dropped = select_keyframes(np.full(10, 1.0), np.full(10, 1.0), FramesConfig(stride=3, max_frames=0, min_motion_px=0))
    assert keep == [0, 3, 6, 9]


@pytest.mark.parametrize("model,dist", [("OPENCV", [-0.2, 0.05, 0.001, -0.001]), ("OPENCV_FISHEYE", [-0.05, 0.01, 0.0, 0.0])])
def test_undistortion_moves_points_to_the_pinhole_projection(model, dist):
    intr = Intrinsics(model, 320, 240, 200.0, 200.0, 159.5, 119.5, tuple(dist))
    und = Undistorter(intr, 160, 120)  # undistort and halve
    K = intr.K
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-0.5, 0.5, 12), rng.uniform(-0.4, 0.4, 12), np.ones(12)])
    if model == "OPENCV_FISHEYE":
        uv, _ = cv2.fisheye.projectPoints(X[None], np.zeros(3), np.zeros(3), K, np.array(dist))
    else:
        uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.array(dist))
    uv = uv.reshape(-1, 2)
    Kout = und.out.K
    expected = (Kout @ X.T).T
    expected = expected[:, :2] / expected[:, 2:]
    for (u, v), (eu, ev) in zip(uv, expected):
        img = np.zeros((240, 320), np.float32)
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 5 * 16, 255, -1, shift=4)
        out = und.image(np.dstack([img] * 3).astype(np.uint8))[..., 0].astype(np.float64)
        ys, xs = np.nonzero(out > 10)
        w = out[ys, xs]
        cu, cv_ = (xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()
        assert abs(cu - eu) < 0.4 and abs(cv_ - ev) < 0.4
    assert und.out.model == "PINHOLE" and und.out.width == 160


def test_run_on_a_folder_writes_images_masks_camera(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(8):
        cv2.imwrite(str(src / f"img_{i:03d}.png"), endoscope_frame(shift=3 * i, seed=0))
    cv2.imwrite(str(src / "fov_mask.png"), np.full((120, 160), 255, np.uint8))  # ignored: a mask, not a frame
    calib = write_calib(tmp_path / "calib.yaml", width=320, height=240, fx=200.0, fy=200.0, cx=159.5, cy=119.5)
    res = run(FramesConfig(max_frames=0, max_size_px=80), source=src, intrinsics=calib, out_dir=tmp_path / "out")
    assert res.names == [f"img_{i:03d}" for i in range(8)]
    cam = load_intrinsics(res.camera_path)
    assert (cam.width, cam.height) == (80, 60)
    assert cam.fx == pytest.approx(50.0) and cam.cx == pytest.approx(39.5)  # 320 -> 160 (frames) -> 80
    img = cv2.imread(str(res.images_dir / "img_000.png"))
    mask = cv2.imread(str(res.masks_dir / "img_000.png"), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (60, 80, 3) and mask.shape == (60, 80)
    assert set(np.unique(mask)) <= {0, 255}
    assert mask[30, 40] == 255 and mask[0, 0] == 0  # centre valid, dark corner outside
    info = json.loads(res.summary_path.read_text(encoding="utf-8"))
    assert info["num_keyframes"] == 8 and info["num_source_frames"] == 8
    assert [f["source_index"] for f in info["frames"]] == list(range(8))


def test_run_on_a_video_with_a_mask_file(tmp_path):
    video = tmp_path / "v.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    assert wr.isOpened()
    for i in range(12):
        wr.write(endoscope_frame(shift=2 * i))
    wr.release()
    mask = np.zeros((120, 160), np.uint8)
    mask[10:110, 20:140] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    res = run(
        FramesConfig(max_frames=6, mask_specular=False, fov_erode_px=0),
        source=video,
        intrinsics=write_calib(tmp_path / "c.yaml"),
        out_dir=tmp_path / "out",
        mask=tmp_path / "m.png",
    )
    assert len(res.names) == 6 and all(n.isdigit() and len(n) == 5 for n in res.names)
    idx = [int(n) for n in res.names]
    assert idx == sorted(idx) and idx[0] <= 2 and idx[-1] >= 9  # spread over the video
    m = cv2.imread(str(res.masks_dir / f"{res.names[1]}.png"), cv2.IMREAD_GRAYSCALE)
    assert (m > 0).sum() == (mask > 0).sum()


def test_clear_errors(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    cv2.imwrite(str(src / "a.png"), endoscope_frame())
    cv2.imwrite(str(src / "b.png"), endoscope_frame(shift=3))
    out = tmp_path / "out"
    with pytest.raises(InputError, match="not found"):
        run(FramesConfig(), source=src, intrinsics=tmp_path / "none.yaml", out_dir=out)
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: PINHOLE\nwidth: 160\n")
    with pytest.raises(InputError, match="lacks"):
        run(FramesConfig(), source=src, intrinsics=bad, out_dir=out)
    with pytest.raises(InputError, match="aspect"):
        run(FramesConfig(), source=src, intrinsics=write_calib(tmp_path / "c.yaml", width=200, height=100), out_dir=out)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no images"):
        run(FramesConfig(), source=empty, intrinsics=write_calib(tmp_path / "c2.yaml"), out_dir=out)
    black = tmp_path / "black"
    black.mkdir()
    for i in range(3):
        cv2.imwrite(str(black / f"{i}.png"), np.zeros((120, 160, 3), np.uint8))
    with pytest.raises(InputError, match="flat"):
        run(FramesConfig(), source=black, intrinsics=write_calib(tmp_path / "c3.yaml"), out_dir=out)
    with pytest.raises(InputError, match="mask"):
        run(FramesConfig(), source=src, intrinsics=write_calib(tmp_path / "c4.yaml"), out_dir=out, mask=tmp_path / "nomask.png")
    assert not (out / "images").exists()  # nothing half-written


def test_fisheye_undistortion_keeps_the_whole_field_of_view():
    intr = Intrinsics("OPENCV_FISHEYE", 320, 256, 150.0, 150.0, 159.5, 127.5, (-0.02, 0.004, -0.001, 0.0))
    yy, xx = np.mgrid[:256, :320]
    valid = np.hypot(xx - 159.5, yy - 127.5) <= 150
    und = Undistorter(intr, 320, 256, valid=valid)
    assert und.out.fx < 150.0 and und.out.fx == und.out.fy
    crop = Undistorter(intr, 320, 256, valid=valid, keep_fov=False)
    assert crop.out.fx == pytest.approx(150.0)
    contours, _ = cv2.findContours(valid.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    edge = np.concatenate(contours).reshape(-1, 1, 2).astype(np.float64)
    out = cv2.fisheye.undistortPoints(edge, intr.K, np.array(intr.dist), P=und.out.K).reshape(-1, 2)
    assert out[:, 0].min() >= -0.6 and out[:, 0].max() <= 319.6
    assert out[:, 1].min() >= -0.6 and out[:, 1].max() <= 255.6
    assert abs(out[:, 1].min() + 0.5) < 1.0 or abs(out[:, 0].min() + 0.5) < 1.0  # and just fits
    # the undistorted field of view holds as much as the crop-free output can
    assert und.mask(valid).mean() > crop.mask(valid).mean() * 0.6


def test_view_change_measures_the_image_motion_and_flags_a_jump():
    import cv2 as _cv2

    from pipeline.frames.stage import FLOW_FAILED_CHANGE, view_change

    dis = _cv2.DISOpticalFlow_create(_cv2.DISOPTICAL_FLOW_PRESET_FAST)
    big = texture(240, 400, seed=3)
    a = big[40:130, 40:200]
    b = big[40:130, 44:204]  # the view moved 4 px of a 160 px wide thumbnail
    change, consistent = view_change(a, b, None, dis)
    assert abs(change - 4 / 160) < 0.004 and consistent > 0.8
    still, _ = view_change(a, a.copy(), None, dis)
    assert still < 0.002
    other = texture(90, 160, seed=8)  # another place: no consistent flow
    jump, k = view_change(a, other, None, dis)
    assert jump == FLOW_FAILED_CHANGE and k < 0.3


def test_keyframes_follow_the_view_change_and_a_cap_that_breaks_overlap_warns(tmp_path, caplog):
    n = 40
    change = np.full(n, 0.02)
    change[10:20] = 0.00002  # the scope stops (a frozen picture): these frames add nothing
    change[30:] = 0.09  # the view turns fast: every frame is needed
    cfg = FramesConfig(max_frames=0, min_sharpness_ratio=0.0, min_motion_px=0.0)
    keep, dropped = select_keyframes(np.full(n, 1.0), np.full(n, 1.0), cfg, change)
    assert all(i in keep for i in range(30, n)) and all(i in keep for i in range(0, 10))
    assert sum(i in keep for i in range(10, 20)) <= 2 and all("view barely changed" in dropped[i] for i in range(11, 20) if i in dropped)
    # a cap keeps exactly max_frames, spread by view change: the fast stretch keeps more frames
    cfg = FramesConfig(max_frames=20, min_sharpness_ratio=0.0, min_motion_px=0.0, min_view_change=0.0)
    keep, dropped = select_keyframes(np.full(n, 1.0), np.full(n, 1.0), cfg, change)
    assert len(keep) == 20
    assert sum(i >= 30 for i in keep) >= 8 and sum(10 <= i < 20 for i in keep) <= 2
    assert all("max_frames" in r for r in dropped.values())
    # through run(): a cap that leaves too large a gap is named in the log and in frames.json
    src = tmp_path / "src"
    src.mkdir()
    for i in range(12):
        _ = cv2.imwrite(str(src / f"f{i:02d}.png"), endoscope_frame(shift=6 * i, seed=0))
    calib = write_calib(tmp_path / "calib.yaml")
    res = run(FramesConfig(max_frames=3, max_view_change=0.05, min_sharpness_ratio=0.0), source=src, intrinsics=calib,
              out_dir=tmp_path / "out")
    info = json.loads(res.summary_path.read_text(encoding="utf-8"))
    assert len(res.names) == 3 and info["overlap_warning"] and "raise frames.max_frames" in info["overlap_warning"]
    assert info["max_view_change_between_keyframes"] > 0.05
    assert any("max_frames" in r.message for r in caplog.records)
    res = run(FramesConfig(max_frames=0, min_sharpness_ratio=0.0), source=src, intrinsics=calib, out_dir=tmp_path / "all")
    info = json.loads(res.summary_path.read_text(encoding="utf-8"))
    assert len(res.names) == 12 and info["overlap_warning"] is None
    assert all(f["view_change"] > 0.02 for f in info["frames"][1:])  # 6 px of 160 per frame
