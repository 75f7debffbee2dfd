"""Frames stage: keyframes, masks and undistorted PINHOLE intrinsics from a video or a folder.

Pipeline per run:

1. read the source (mp4/avi/mkv/... through OpenCV, or a folder of images, sorted by name);
2. score each frame: sharpness (variance of the Laplacian inside the field of view), motion
   (mean absolute difference of a 64 px grey thumbnail to the previous frame) and view change
   (median DIS optical flow to the previous frame on a 160 px thumbnail, as a fraction of the
   width; a flow that fails its forward-backward check counts as a large change);
3. drop blurred frames (sharpness below ``min_sharpness_ratio`` x the local median) and
   stationary ones (grey motion or view change since the last kept frame below
   ``min_motion_px`` / ``min_view_change``): a moving scope keeps every frame, so neighbouring
   keyframes overlap. Only above ``max_frames`` are frames thinned, evenly along the cumulative
   view change (the sharpest of each bin), with a warning when that leaves a gap above
   ``max_view_change``; or every ``stride``-th frame;
4. undistort (OPENCV / OPENCV_FISHEYE) and resize; the output camera is PINHOLE;
5. masks: a given mask image, or the detected circular field of view, minus dilated
   specular highlights; 255 = valid pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import Intrinsics, load_intrinsics, save_intrinsics
from pipeline.errors import InputError
from pipeline.frames.config import FramesConfig
from pipeline.io.video import FrameSource
from pipeline.io_utils import atomic_dir, write_json
from pipeline.log import get_logger, progress

log = get_logger(__name__)

THUMB_PX = 64
FLOW_THUMB_PX = 160
FLOW_FAILED_CHANGE = 0.25  # view change assigned to a frame pair whose flow is inconsistent


@dataclass
class FramesResult:
    """Outputs of the frames stage."""

    images_dir: Path
    masks_dir: Path
    camera_path: Path
    summary_path: Path
    names: list[str] = field(default_factory=list)
    num_source_frames: int = 0
    width: int = 0
    height: int = 0


# ----------------------------------------------------------------------------------------------
# image measures
# ----------------------------------------------------------------------------------------------


def sharpness(gray: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Variance of the Laplacian of a grey image (optionally inside ``mask`` > 0).

    Args:
        gray: (H, W) uint8 or float image.
        mask: optional (H, W) mask; pixels whose 3x3 neighbourhood leaves the mask are ignored.
    """
    lap = cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=3)
    if mask is not None:
        inner = cv2.erode((mask > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        vals = lap[inner]
        if vals.size < 16:
            return 0.0
        return float(vals.var())
    return float(lap.var())


def detect_fov_mask(mean_gray: np.ndarray, threshold: float = 20.0) -> np.ndarray:
    """Field of view of an endoscope from a (temporal mean) grey frame; bool (H, W).

    Dark pixels connected to the image border are outside; the valid region is the convex hull
    of the largest remaining component, so dark lumen in the middle stays inside. An image
    without a dark border gives an all-true mask.
    """
    h, w = mean_gray.shape
    dark = (mean_gray < threshold).astype(np.uint8)
    n, labels = cv2.connectedComponents(dark, connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.isin(labels, border[border > 0]) & (dark > 0)
    inside = (~outside).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(inside, connectivity=4)
    if n <= 1:
        return np.zeros((h, w), bool)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    comp = (labels == biggest).astype(np.uint8)
    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    hull = cv2.convexHull(np.concatenate(contours))
    out = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(out, hull, 1)
    return out > 0


def specular_mask(
    bgr: np.ndarray, value: float = 235.0, max_saturation: float = 40.0, dilate_px: int = 4, min_area_px: int = 4
) -> np.ndarray:
    """Specular highlights: bright, unsaturated blobs, dilated; bool (H, W), True = highlight."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    spec = ((hsv[..., 2] >= value) & (hsv[..., 1] <= max_saturation)).astype(np.uint8)
    if min_area_px > 1 and spec.any():
        n, labels, stats, _ = cv2.connectedComponentsWithStats(spec, connectivity=8)
        keep = np.zeros(n, bool)
        keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_px
        spec = keep[labels].astype(np.uint8)
    if dilate_px > 0 and spec.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        spec = cv2.dilate(spec, k)
    return spec > 0


def view_change(prev: np.ndarray, cur: np.ndarray, mask: np.ndarray | None, dis) -> tuple[float, float]:
    """How far the view moved between two grey thumbnails; ``(change, consistent)``.

    ``change`` is the median optical-flow magnitude over the forward-backward consistent pixels
    inside ``mask``, as a fraction of the thumbnail width; ``consistent`` the fraction of mask
    pixels whose backward flow returns within 1 px. Under 30 % consistent, the flow is taken as
    failed and the change as ``FLOW_FAILED_CHANGE`` (the frames barely overlap).
    """
    prev, cur = np.ascontiguousarray(prev), np.ascontiguousarray(cur)
    h, w = cur.shape
    fwd = dis.calc(prev, cur, None)
    bwd = dis.calc(cur, prev, None)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    mx, my = xx + fwd[..., 0], yy + fwd[..., 1]
    back = cv2.remap(bwd, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(1e3, 1e3))
    err = np.hypot(fwd[..., 0] + back[..., 0], fwd[..., 1] + back[..., 1])
    valid = np.ones((h, w), bool) if mask is None else mask
    ok = valid & (err < 1.0)
    consistent = float(ok.sum() / max(1, valid.sum()))
    if consistent < 0.3:
        return FLOW_FAILED_CHANGE, consistent
    mag = np.hypot(fwd[..., 0], fwd[..., 1])[ok]
    return float(np.median(mag) / w), consistent


def _drop_stationary(cand: list[int], step: np.ndarray, minimum: float, dropped: dict[int, str], why) -> list[int]:
    """Keep a candidate only when ``step`` accumulated since the last kept frame (the sum of the
    consecutive differences, ``step[0]`` ignored) reaches ``minimum``; the others go to
    ``dropped`` with ``why(moved, last_kept)``."""
    cum = np.concatenate([[0.0], np.cumsum(step[1:])])
    keep = [cand[0]]
    for i in cand[1:]:
        moved = cum[i] - cum[keep[-1]]
        if moved < minimum:
            dropped[i] = why(moved, keep[-1])
        else:
            keep.append(i)
    return keep


def select_keyframes(
    sharp: np.ndarray, motion: np.ndarray, cfg: FramesConfig, change: np.ndarray | None = None
) -> tuple[list[int], dict[int, str]]:
    """Indices of the keyframes and, for the rest, why they were dropped.

    Args:
        sharp: (N,) sharpness per frame.
        motion: (N,) grey-level motion to the previous frame (motion[0] is ignored).
        change: (N,) view change to the previous frame (fraction of the width; change[0] is
            ignored); None = thin by ``motion`` instead and skip the view-change rules.
    """
    n = len(sharp)
    dropped: dict[int, str] = {}
    cand = list(range(n))
    if cfg.stride > 1:
        for i in cand:
            if i % cfg.stride:
                dropped[i] = f"stride {cfg.stride}"
        cand = [i for i in cand if i % cfg.stride == 0]
    if cfg.min_sharpness_ratio > 0 and len(cand) > 2:
        half = max(1, cfg.sharpness_window // 2)
        s = sharp[cand]
        keep = []
        for j, i in enumerate(cand):
            local = np.median(s[max(0, j - half) : j + half + 1])
            if s[j] < cfg.min_sharpness_ratio * local:
                dropped[i] = f"blurred (sharpness {s[j]:.1f} < {cfg.min_sharpness_ratio} x local median {local:.1f})"
            else:
                keep.append(i)
        cand = keep
    if cfg.min_motion_px > 0 and len(cand) > 1:
        cand = _drop_stationary(cand, motion, cfg.min_motion_px, dropped, lambda moved, last: (
            f"no motion ({moved:.2f} < {cfg.min_motion_px} grey levels since {last})"))
    if change is not None and cfg.min_view_change > 0 and len(cand) > 1:
        cand = _drop_stationary(cand, change, cfg.min_view_change, dropped, lambda moved, last: (
            f"view barely changed ({moved:.4f} < {cfg.min_view_change} of the width since {last})"))
    if cfg.max_frames > 0 and len(cand) > cfg.max_frames and cfg.stride <= 1:
        step = motion if change is None else change
        cum = np.concatenate([[0.0], np.cumsum(step[1:])])
        c = cum[cand]
        edges = np.linspace(c[0], c[-1] + 1e-9, cfg.max_frames + 1)
        chosen = []
        for b in range(cfg.max_frames):
            in_bin = [i for i, ci in zip(cand, c) if edges[b] <= ci < edges[b + 1]]
            if in_bin:
                chosen.append(max(in_bin, key=lambda i: sharp[i]))
        chosen_set = set(chosen)
        # a fast stretch spans several bins and leaves some empty: fill up to max_frames by
        # splitting the largest remaining gaps (in cumulative change), so the cap is reached
        while len(chosen_set) < cfg.max_frames:
            kept = sorted(chosen_set)
            gaps = [(cum[b] - cum[a], a, b) for a, b in zip(kept, kept[1:])]
            best = None
            for _, a, b in sorted(gaps, reverse=True):
                inner = [i for i in cand if a < i < b]
                if inner:
                    mid = 0.5 * (cum[a] + cum[b])
                    best = min(inner, key=lambda i: abs(cum[i] - mid))
                    break
            if best is None:
                break
            chosen_set.add(best)
        for i in cand:
            if i not in chosen_set:
                dropped[i] = f"thinned to frames.max_frames {cfg.max_frames} (not the sharpest of its motion bin)"
        cand = sorted(chosen_set)
    elif cfg.max_frames > 0 and len(cand) > cfg.max_frames:
        for i in cand[cfg.max_frames :]:
            dropped[i] = f"beyond max_frames {cfg.max_frames}"
        cand = cand[: cfg.max_frames]
    return cand, dropped


# ----------------------------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------------------------


def output_size(width: int, height: int, max_size_px: int) -> tuple[int, int]:
    """Output (width, height) with the longer side at most ``max_size_px`` (0 = unchanged)."""
    if max_size_px <= 0 or max(width, height) <= max_size_px:
        return width, height
    s = max_size_px / max(width, height)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


class Undistorter:
    """Undistort and resize frames of one calibrated camera into a PINHOLE camera.

    Without distortion the output camera is the input one scaled. With distortion the output
    keeps the principal point and, when ``keep_fov``, lowers the focal length just enough for the
    whole valid region (``valid``, default the whole image) to fit in the output frame: a wide
    fisheye would otherwise lose its periphery. It never raises the focal length.
    """

    def __init__(self, intr: Intrinsics, out_w: int, out_h: int, valid: np.ndarray | None = None, keep_fov: bool = True):
        self.src = intr
        base = Intrinsics("PINHOLE", intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy).scaled(out_w, out_h)
        self.out = base
        self.maps = None
        if not intr.is_distorted:
            return
        K = intr.K
        fisheye = intr.model == "OPENCV_FISHEYE"
        D = np.array(intr.dist[:4] if fisheye else intr.dist, np.float64)
        if keep_fov:
            if valid is None or not valid.any():
                valid = np.ones((intr.height, intr.width), bool)
            contours, _ = cv2.findContours(valid.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            pts = np.concatenate(contours).reshape(-1, 1, 2).astype(np.float64)
            if fisheye:
                xn = cv2.fisheye.undistortPoints(pts, K, D).reshape(-1, 2)
            else:
                xn = cv2.undistortPoints(pts, K, D).reshape(-1, 2)
            xn = xn[np.all(np.isfinite(xn), 1) & (np.abs(xn).max(1) < 3.0)]  # ignore > ~143 deg
            if len(xn):
                # output pixel = f' * x_n + c (OpenCV convention: pixels 0 .. W-1)
                c = base.K[:2, 2]
                f = (base.fx, base.fy)
                scales = [1.0]
                for axis, size in ((0, out_w), (1, out_h)):
                    lo, hi = xn[:, axis].min(), xn[:, axis].max()
                    if hi > 1e-9:
                        scales.append((size - 0.5 - c[axis]) / (hi * f[axis]))
                    if lo < -1e-9:
                        scales.append((-0.5 - c[axis]) / (lo * f[axis]))
                s = min(scales)
                if s < 1.0:
                    s = float(s)
                    self.out = Intrinsics("PINHOLE", out_w, out_h, base.fx * s, base.fy * s, base.cx, base.cy)
        Knew = self.out.K
        if fisheye:
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), Knew, (out_w, out_h), cv2.CV_32FC1)
        else:
            m1, m2 = cv2.initUndistortRectifyMap(K, D, np.eye(3), Knew, (out_w, out_h), cv2.CV_32FC1)
        self.maps = (m1, m2)

    def image(self, bgr: np.ndarray) -> np.ndarray:
        if self.maps is not None:
            return cv2.remap(bgr, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if (bgr.shape[1], bgr.shape[0]) != (self.out.width, self.out.height):
            return cv2.resize(bgr, (self.out.width, self.out.height), interpolation=cv2.INTER_AREA)
        return bgr

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """Bool mask in source pixels -> bool mask in output pixels (outside the source = False)."""
        m = mask.astype(np.uint8) * 255
        if self.maps is not None:
            out = cv2.remap(m, *self.maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        elif (m.shape[1], m.shape[0]) != (self.out.width, self.out.height):
            out = cv2.resize(m, (self.out.width, self.out.height), interpolation=cv2.INTER_AREA)
        else:
            out = m
        return out >= 250


def load_mask_image(path: Path, width: int, height: int) -> np.ndarray:
    """A mask image (non-zero = valid) resized to ``width`` x ``height``; bool."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mask file {path} not found; pass --mask FILE with a valid-pixel image")
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"cannot read mask image {path}; use a PNG/BMP with 0 = invalid")
    if (m.shape[1], m.shape[0]) != (width, height):
        if abs(m.shape[1] / m.shape[0] - width / height) > 0.01:
            raise InputError(f"mask {path} is {m.shape[1]}x{m.shape[0]} but the frames are {width}x{height} "
                             "(another aspect ratio); pass a mask drawn on a frame of this video")
        m = cv2.resize(m, (width, height), interpolation=cv2.INTER_NEAREST)
    valid = m > 127
    if valid.mean() < 0.01:
        raise InputError(f"mask {path} marks almost no pixel valid (<1 %); 255 (white) = valid")
    return valid


# ----------------------------------------------------------------------------------------------
# stage
# ----------------------------------------------------------------------------------------------


@dataclass
class _FrameScores:
    """Per-source-frame measures of pass 1 (index = source frame index) and the frame size."""

    sharpness: np.ndarray
    motion: np.ndarray
    view_change: np.ndarray
    flow_consistent: list[float]
    mean_small: np.ndarray
    """Sum of the 480 px grey frames (float64); divide by ``n_frames`` for the mean."""
    width: int
    height: int
    fixed_mask: np.ndarray | None
    """The ``mask`` image as bool (H, W) in source pixels, or None."""

    @property
    def n_frames(self) -> int:
        return len(self.sharpness)


def _score_frames(cfg: FramesConfig, src: FrameSource, mask: Path | None) -> _FrameScores:
    """Pass 1 over every frame: sharpness, grey motion, view change (optical flow) and the mean frame."""
    sharp, motion, change, consistent = [], [], [], []
    prev = None
    prev_flow = None
    flow_mask = None
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    mean_acc = None
    width = height = None
    fixed_mask_src = None
    total = None if src.is_video else len(src.paths)
    for i, bgr in progress(src.iterate(), total=total, desc="scoring frames"):
        if width is None:
            height, width = bgr.shape[:2]
            if mask is not None:
                fixed_mask_src = load_mask_image(Path(mask), width, height)
        elif bgr.shape[:2] != (height, width):
            raise InputError(f"{src.source}: frame {src.name(i)} is {bgr.shape[1]}x{bgr.shape[0]}, not {width}x{height}; "
                             "every frame of a sequence must have one size")
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        small = cv2.resize(gray, output_size(width, height, 480), interpolation=cv2.INTER_AREA)
        m_small = None
        if fixed_mask_src is not None:
            m_small = cv2.resize(fixed_mask_src.astype(np.uint8), small.shape[::-1], interpolation=cv2.INTER_NEAREST)
        sharp.append(sharpness(small, m_small))
        thumb_size = (THUMB_PX, max(1, round(THUMB_PX * height / width)))
        thumb = cv2.resize(gray, thumb_size, interpolation=cv2.INTER_AREA).astype(np.float32)
        motion.append(0.0 if prev is None else float(np.mean(np.abs(thumb - prev))))
        prev = thumb
        fsize = output_size(width, height, FLOW_THUMB_PX)
        fthumb = cv2.resize(gray, fsize, interpolation=cv2.INTER_AREA)
        if flow_mask is None and fixed_mask_src is not None:
            flow_mask = cv2.resize(fixed_mask_src.astype(np.uint8), fsize, interpolation=cv2.INTER_NEAREST) > 0
        if prev_flow is None:
            change.append(0.0)
            consistent.append(1.0)
        else:
            # without a mask image, dark pixels (border, lumen) carry no flow: leave them out
            c, k = view_change(prev_flow, fthumb, flow_mask if flow_mask is not None else fthumb > cfg.fov_threshold, dis)
            change.append(c)
            consistent.append(k)
        prev_flow = fthumb
        if mean_acc is None:
            mean_acc = small.astype(np.float64)
        else:
            mean_acc += small
    if not sharp:
        raise InputError(f"no frame could be read from {src.source}; is the video empty or corrupt?")
    scores = _FrameScores(np.array(sharp), np.array(motion), np.array(change), consistent, mean_acc, width, height,
                          fixed_mask_src)
    if np.all(scores.sharpness < 1e-3):
        raise InputError(f"{src.source}: every frame is flat (no texture at all); is the video black?")
    return scores


def _field_of_view(cfg: FramesConfig, scores: _FrameScores, src: FrameSource, mask: Path | None) -> tuple[np.ndarray, str]:
    """The field of view in source pixels (bool (H, W)) and how it was found."""
    width, height = scores.width, scores.height
    if scores.fixed_mask is not None:
        return scores.fixed_mask, f"mask image {mask}"
    if cfg.detect_fov:
        mean_small = (scores.mean_small / scores.n_frames).astype(np.float32)
        fov_small = detect_fov_mask(mean_small, cfg.fov_threshold)
        fov_src = cv2.resize(fov_small.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
        if fov_src.mean() < 0.05:
            raise InputError(f"{src.source}: field-of-view detection found no bright region; pass --mask FILE")
        return fov_src, "detected (dark border)"
    return np.ones((height, width), bool), "whole image"


def _overlap_warning(cfg: FramesConfig, src: FrameSource, keep: list[int], dropped: dict, change: np.ndarray):
    """View changes between consecutive keyframes, and a warning when thinning to ``max_frames``
    left one above ``max_view_change`` (or None)."""
    cum_change = np.concatenate([[0.0], np.cumsum(change[1:])])
    gaps = np.diff(cum_change[keep]) if len(keep) > 1 else np.zeros(0)
    if len(gaps) and cfg.max_frames > 0 and len(dropped) and gaps.max() > cfg.max_view_change:
        g = int(np.argmax(gaps))
        if any(r.startswith("thinned") for r in dropped.values()):
            return gaps, (
                f"frames.max_frames {cfg.max_frames} leaves a view change of {gaps[g]:.2f} of the width between "
                f"keyframes {src.name(keep[g])} and {src.name(keep[g + 1])} (> frames.max_view_change "
                f"{cfg.max_view_change}): neighbouring keyframes may not overlap and SfM may split; raise frames.max_frames"
            )
    return gaps, None


def _write_keyframes(cfg: FramesConfig, src: FrameSource, keep: list[int], und: Undistorter, fov: np.ndarray,
                     scores: _FrameScores, out_dir: Path) -> tuple[list[str], list[dict]]:
    """Pass 2: undistorted keyframes into ``images/`` and their masks into ``masks/`` (atomically);
    returns the names and the per-keyframe records of ``frames.json``."""
    records = []
    names = []
    with atomic_dir(out_dir / "images") as img_tmp, atomic_dir(out_dir / "masks") as mask_tmp:
        for i, bgr in progress(src.iterate(set(keep)), total=len(keep), desc="writing keyframes"):
            name = src.name(i)
            img = und.image(bgr)
            valid = fov.copy()
            spec_frac = 0.0
            if cfg.mask_specular:
                spec = specular_mask(
                    img, cfg.specular_value, cfg.specular_max_saturation, cfg.specular_dilate_px, cfg.specular_min_area_px
                )
                spec_frac = float((spec & fov).sum() / max(1, fov.sum()))
                valid &= ~spec
            if not cv2.imwrite(str(img_tmp / f"{name}.png"), img):
                raise InputError(f"cannot write {img_tmp / name}.png")
            cv2.imwrite(str(mask_tmp / f"{name}.png"), valid.astype(np.uint8) * 255)
            names.append(name)
            records.append(
                {
                    "name": name,
                    "source_index": i,
                    "sharpness": scores.sharpness[i],
                    "motion": scores.motion[i],
                    "view_change": float(scores.view_change[i]),
                    "flow_consistent": float(scores.flow_consistent[i]),
                    "valid_fraction": float(valid.mean()),
                    "specular_fraction": spec_frac,
                }
            )
        if len(names) != len(keep):
            raise InputError(f"{src.source}: only {len(names)} of {len(keep)} selected frames could be read back")
    return names, records


def run(cfg: FramesConfig, *, source: Path, intrinsics: Path, out_dir: Path, mask: Path | None = None) -> FramesResult:
    """Choose keyframes of ``source`` and write undistorted images, masks and the camera.

    Args:
        cfg: stage configuration.
        source: video file or folder of images.
        intrinsics: calibration YAML (see :mod:`pipeline.camera`), in pixels of its width/height.
        out_dir: stage folder; receives ``images/``, ``masks/``, ``camera.yaml``, ``frames.json``.
        mask: optional fixed mask image (non-zero = valid) in source pixels.

    Returns:
        :class:`FramesResult`.

    Raises:
        InputError: unreadable source, bad calibration or mask.
    """
    out_dir = Path(out_dir)
    intr = load_intrinsics(intrinsics)
    src = FrameSource(Path(source), cfg.name_format)
    scores = _score_frames(cfg, src, mask)
    width, height, n_src = scores.width, scores.height, scores.n_frames

    # calibration vs frame size
    if (intr.width, intr.height) != (width, height):
        if abs(intr.width / intr.height - width / height) > 0.01:
            raise InputError(
                f"intrinsics {intrinsics} are for {intr.width}x{intr.height} but the frames are "
                f"{width}x{height} (another aspect ratio); calibrate at the video's resolution"
            )
        log.info("scaling intrinsics from %dx%d to the frame size %dx%d", intr.width, intr.height, width, height)
        intr = intr.scaled(width, height)
    out_w, out_h = output_size(width, height, cfg.max_size_px)

    fov_src, fov_how = _field_of_view(cfg, scores, src, mask)
    und = Undistorter(intr, out_w, out_h, valid=fov_src, keep_fov=cfg.undistort_keep_fov)
    fov = und.mask(fov_src)
    if cfg.fov_erode_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.fov_erode_px + 1,) * 2)
        fov = cv2.erode(fov.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0

    keep, dropped = select_keyframes(scores.sharpness, scores.motion, cfg, scores.view_change)
    if not keep:
        raise InputError(f"{src.source}: no keyframe survived selection; lower frames.min_sharpness_ratio")
    gaps, overlap_warning = _overlap_warning(cfg, src, keep, dropped, scores.view_change)
    if overlap_warning:
        log.warning("%s", overlap_warning)
    log.info("frames: %d keyframes of %d source frames (%s field of view)", len(keep), n_src, fov_how)

    out_dir.mkdir(parents=True, exist_ok=True)
    names, records = _write_keyframes(cfg, src, keep, und, fov, scores, out_dir)
    camera_path = save_intrinsics(out_dir / "camera.yaml", und.out)
    summary = {
        "source": str(src.source),
        "source_kind": "video" if src.is_video else "folder",
        "num_source_frames": n_src,
        "num_keyframes": len(names),
        "width": out_w,
        "height": out_h,
        "input_camera": intr.to_dict(),
        "undistorted": intr.is_distorted,
        "fov": fov_how,
        "fov_fraction": float(fov.mean()),
        "max_view_change_between_keyframes": float(gaps.max()) if len(gaps) else 0.0,
        "overlap_warning": overlap_warning,
        "frames": records,
        "dropped": {src.name(i): r for i, r in sorted(dropped.items())},
    }
    summary_path = write_json(out_dir / "frames.json", summary)
    return FramesResult(
        images_dir=out_dir / "images",
        masks_dir=out_dir / "masks",
        camera_path=camera_path,
        summary_path=summary_path,
        names=names,
        num_source_frames=n_src,
        width=out_w,
        height=out_h,
    )
