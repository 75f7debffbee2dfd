"""Image statistics that decide SfM and MVS, measured inside the field of view of endoscope frames.

Used to calibrate the phantom's appearance against real video (``scripts/phantom_realism.py``).
Every statistic is measured on the frames as the pipeline's sfm stage sees them (real frames
resized to ``640 x 360``, phantom frames decoded from ``video.mp4`` at their own size), inside
the field-of-view mask eroded by ``erode_px`` so that the dark rim does not count as texture:

* ``sift_per_kpx``: SIFT keypoints per 1000 valid pixels, extracted by pycolmap with the sfm
  stage's options (``SfmConfig.sift_peak_threshold``, ``max_num_features``), masked as the
  frames stage masks a keyframe (field of view minus its dilated specular highlights);
* ``grad_median`` / ``grad_p90``: gradient magnitude of the 8-bit grey image, unnormalised
  3 x 3 Sobel (``sqrt(gx^2 + gy^2)``, i.e. 8x the per-pixel derivative in grey levels);
* ``psd_slope``: slope of the radially averaged power spectrum of the grey image (log power vs
  log spatial frequency) over ``PSD_BAND_CPP`` cycles per pixel, on the largest centred square
  inside the field of view, mean removed, Hann-windowed;
* ``spec_fraction``: share of valid pixels that are specular highlights (HSV value >= 235 and
  saturation <= 40 on 0..255, the frames stage's thresholds); ``spec_blob_median_ppm``: the
  median area of one highlight blob (8-connected, >= 4 px as in the frames stage), in parts per million of the valid
  area (so that it compares across image sizes); ``spec_blob_median_px`` the same in pixels;
* ``blur_lapvar``: variance of the 3 x 3 Laplacian of the grey image (higher = sharper);
* ``inliers_per_pair``: median number of two-view inlier matches of sequential pairs
  (frame i, i+1), pycolmap's matching and geometric verification with the sfm stage's options.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.frames.config import FramesConfig

#: band of the power-spectrum slope fit, cycles per pixel (above the illumination falloff, below
#: the noise/JPEG floor)
PSD_BAND_CPP = (0.02, 0.20)
#: frames-stage specular thresholds (HSV on 0..255)
SPEC_VALUE, SPEC_MAX_SAT = FramesConfig().specular_value, FramesConfig().specular_max_saturation
STAT_KEYS = ("sift_per_kpx", "grad_median", "grad_p90", "psd_slope", "spec_fraction", "spec_blob_median_ppm",
             "blur_lapvar", "inliers_per_pair")


@dataclass
class FrameSet:
    """Frames to measure: RGB uint8 images of one size, a field-of-view mask, a pinhole camera."""

    name: str
    images: list[np.ndarray]
    """(H,W,3) uint8 RGB frames, in temporal order."""
    mask: np.ndarray
    """(H,W) bool field of view."""
    focal_px: float
    """Focal length at this image size, px (for the two-view geometry)."""


@dataclass
class RealismStats:
    """Statistics of one :class:`FrameSet` (medians over frames; see the module docstring)."""

    name: str
    frames: int
    width: int
    height: int
    sift_per_kpx: float
    grad_median: float
    grad_p90: float
    psd_slope: float
    spec_fraction: float
    spec_blob_median_ppm: float
    spec_blob_median_px: float
    blur_lapvar: float
    inliers_per_pair: float

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------- loading


def _resize(img: np.ndarray, size: tuple[int, int], interp=cv2.INTER_AREA) -> np.ndarray:
    return cv2.resize(img, size, interpolation=interp) if (img.shape[1], img.shape[0]) != size else img


def load_real(folder: str | Path, size: tuple[int, int] = (640, 360), max_frames: int = 0) -> FrameSet:
    """A shared real sinus folder (``*.jpg``, ``undistorted_mask.bmp``, ``camera_intrinsics_per_view``)."""
    d = Path(folder)
    files = sorted(d.glob("*.jpg"))
    if not files:
        raise InputError(f"no *.jpg frames in {d}")
    if max_frames:
        files = files[:max_frames]
    mpath = d / "undistorted_mask.bmp"
    if not mpath.is_file():
        raise InputError(f"{mpath} not found")
    m = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE)
    w0 = m.shape[1]
    mask = _resize(m, size, cv2.INTER_NEAREST) > 127
    vals = (d / "camera_intrinsics_per_view").read_text(encoding="utf-8").split()
    f0 = float(vals[0])
    imgs = [_resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), size) for p in files]
    return FrameSet(d.name, imgs, mask, f0 * size[0] / w0)


def load_phantom(folder: str | Path, use_video: bool = True, max_frames: int = 0) -> FrameSet:
    """A phantom folder: frames decoded from ``video.mp4`` (what the pipeline reads) or ``frames/``."""
    from pipeline.camera import load_intrinsics

    d = Path(folder)
    intr = load_intrinsics(d / "intrinsics.yaml")
    mask = cv2.imread(str(d / "mask.png"), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise InputError(f"{d / 'mask.png'} not found; not a phantom folder")
    imgs: list[np.ndarray] = []
    if use_video and (d / "video.mp4").is_file():
        cap = cv2.VideoCapture(str(d / "video.mp4"))
        while True:
            ok, fr = cap.read()
            if not ok:
                break
            imgs.append(cv2.cvtColor(fr[: intr.height, : intr.width], cv2.COLOR_BGR2RGB))
        cap.release()
    else:
        imgs = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted((d / "frames").glob("*.png"))]
    if not imgs:
        raise InputError(f"no frames in {d}")
    if max_frames:
        imgs = imgs[:max_frames]
    return FrameSet(d.name, imgs, mask > 127, float(intr.fx))


# ----------------------------------------------------------------------------- per-frame statistics


def _eroded(mask: np.ndarray, erode_px: int) -> np.ndarray:
    if erode_px <= 0:
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1,) * 2)
    return cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0


def _psd_square(mask: np.ndarray) -> tuple[slice, slice]:
    """The largest centred square whose pixels are all inside ``mask``."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    cy, cx = int(round(ys.mean())), int(round(xs.mean()))
    half = 4
    while True:
        nh = half + 2
        sl = (slice(cy - nh, cy + nh), slice(cx - nh, cx + nh))
        if cy - nh < 0 or cx - nh < 0 or cy + nh > h or cx + nh > w or not mask[sl].all():
            break
        half = nh
    return slice(cy - half, cy + half), slice(cx - half, cx + half)


def psd_slope(gray: np.ndarray, band=PSD_BAND_CPP) -> float:
    """Slope of log(radially averaged power) vs log(frequency) over ``band`` (cycles/px) of a square patch."""
    g = gray.astype(np.float64)
    n = g.shape[0]
    g = g - g.mean()
    win = np.hanning(n)
    P = np.abs(np.fft.fftshift(np.fft.fft2(g * np.outer(win, win)))) ** 2
    fy, fx = np.meshgrid(np.fft.fftshift(np.fft.fftfreq(n)), np.fft.fftshift(np.fft.fftfreq(n)), indexing="ij")
    fr = np.hypot(fx, fy)
    edges = np.linspace(band[0], band[1], 13)
    f_mid, p_mid = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (fr >= a) & (fr < b)
        if sel.any():
            f_mid.append(fr[sel].mean())
            p_mid.append(P[sel].mean())
    p_mid = np.maximum(np.asarray(p_mid), 1e-30)
    return float(np.polyfit(np.log(f_mid), np.log(p_mid), 1)[0])


def frame_stats(rgb: np.ndarray, mask: np.ndarray, psd_sl: tuple[slice, slice]) -> dict:
    """Gradient, spectrum, specular and blur statistics of one frame inside ``mask`` (already eroded)."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    gf = gray.astype(np.float32)
    gx = cv2.Sobel(gf, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gf, cv2.CV_32F, 0, 1, ksize=3)
    gm = np.hypot(gx, gy)[mask]
    lap = cv2.Laplacian(gf, cv2.CV_32F, ksize=1)[mask]
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    spec = (hsv[..., 2] >= SPEC_VALUE) & (hsv[..., 1] <= SPEC_MAX_SAT) & mask
    n_valid = int(mask.sum())
    nlab, _, st, _ = cv2.connectedComponentsWithStats(spec.astype(np.uint8), connectivity=8)
    areas = st[1:, cv2.CC_STAT_AREA]
    areas = areas[areas >= FramesConfig().specular_min_area_px]
    return {
        "grad_median": float(np.median(gm)),
        "grad_p90": float(np.percentile(gm, 90)),
        "psd_slope": psd_slope(gray[psd_sl]),
        "spec_fraction": float(spec.sum()) / max(n_valid, 1),
        "blob_areas": areas.astype(np.float64),
        "blur_lapvar": float(np.var(lap)),
        "n_valid": n_valid,
    }


# ----------------------------------------------------------------------------- SIFT and matching


def sift_and_matches(fs: FrameSet, mask: np.ndarray, work: Path) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints per frame (N,), inlier matches of pairs (i, i+1) (N-1,)) with the sfm stage's options."""
    import pycolmap

    from pipeline.sfm.config import SfmConfig
    from pipeline.sfm.stage import matching_threads

    cfg = SfmConfig()
    pycolmap.logging.minloglevel = 2
    img_dir, mdir = work / "images", work / "masks"
    img_dir.mkdir(parents=True)
    mdir.mkdir()
    names = [f"{i:05d}.png" for i in range(len(fs.images))]
    from pipeline.frames.stage import specular_mask

    fc = FramesConfig()
    for n, im in zip(names, fs.images):
        bgr = cv2.cvtColor(im, cv2.COLOR_RGB2BGR)
        valid = mask.copy()
        if fc.mask_specular:  # as the frames stage writes a keyframe's mask
            valid &= ~specular_mask(bgr, fc.specular_value, fc.specular_max_saturation, fc.specular_dilate_px,
                                    fc.specular_min_area_px)
        cv2.imwrite(str(img_dir / n), bgr)
        cv2.imwrite(str(mdir / f"{n}.png"), valid.astype(np.uint8) * 255)
    h, w = mask.shape
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(repr(float(v)) for v in (fs.focal_px, fs.focal_px, w / 2.0, h / 2.0))
    reader.mask_path = str(mdir)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = 1
    ext.use_gpu = False
    ext.sift.max_num_features = cfg.max_num_features
    ext.sift.peak_threshold = cfg.sift_peak_threshold
    db_path = work / "database.db"
    pycolmap.extract_features(db_path, img_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = matching_threads(cfg)
    match.use_gpu = False
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 1
    pairing.quadratic_overlap = False
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = cfg.random_seed
    pycolmap.match_sequential(db_path, matching_options=match, pairing_options=pairing,
                              verification_options=verify, device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(db_path)
    try:
        id_to_idx = {img.image_id: names.index(img.name) for img in db.read_all_images()}
        kp = np.zeros(len(names))
        for i, k in id_to_idx.items():
            kp[k] = db.num_keypoints_for_image(i)
        pair_ids, inl = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    pairs = np.zeros(max(len(names) - 1, 0))
    for pid, k in zip(pair_ids, inl):
        a, b = (id_to_idx[i] for i in pycolmap.pair_id_to_image_pair(pid))
        if abs(a - b) == 1:
            pairs[min(a, b)] = k
    return kp, pairs


def measure(fs: FrameSet, erode_px: int = 6, with_sfm: bool = True) -> RealismStats:
    """Every statistic of ``fs`` (medians over its frames)."""
    mask = _eroded(fs.mask, erode_px)
    if mask.sum() < 1000:
        raise InputError(f"{fs.name}: field of view has only {int(mask.sum())} valid pixels")
    sl = _psd_square(mask)
    per = [frame_stats(im, mask, sl) for im in fs.images]
    n_valid = per[0]["n_valid"]
    blobs = np.concatenate([p["blob_areas"] for p in per])
    blob_px = float(np.median(blobs)) if len(blobs) else 0.0
    kp_density, inliers = float("nan"), float("nan")
    if with_sfm:
        work = Path(tempfile.mkdtemp(prefix="realism."))
        try:
            kp, pairs = sift_and_matches(fs, mask, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        kp_density = float(np.median(kp)) * 1000.0 / n_valid
        inliers = float(np.median(pairs)) if len(pairs) else float("nan")
    h, w = fs.mask.shape
    med = lambda k: float(np.median([p[k] for p in per]))  # noqa: E731
    return RealismStats(
        fs.name, len(fs.images), w, h, kp_density, med("grad_median"), med("grad_p90"), med("psd_slope"),
        med("spec_fraction"), blob_px * 1e6 / n_valid, blob_px, med("blur_lapvar"), inliers)


def compare(stats: RealismStats, reference: dict[str, float]) -> dict[str, float]:
    """Relative difference of each statistic to ``reference`` (phantom / real - 1)."""
    out = {}
    for k in STAT_KEYS:
        r, v = reference[k], getattr(stats, k)
        out[k] = float(v / r - 1.0) if r not in (0.0,) and np.isfinite(r) else float("nan")
    return out
