"""A minimal pycolmap SfM run on a phantom folder, and a similarity fit (test oracle helpers)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry import decompose_similarity, umeyama


def run_sfm(phantom_dir: Path, work: Path, erode_px: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    """SIFT (masked) + sequential matching + incremental mapping with the phantom's fixed intrinsics.

    Returns {frame name: camera centre in the SfM frame (3,)} of the largest model.
    """
    import pycolmap

    from pipeline.camera import load_intrinsics

    phantom_dir, work = Path(phantom_dir), Path(work)
    intr = load_intrinsics(phantom_dir / "intrinsics.yaml")
    images = phantom_dir / "frames"
    names = sorted(p.name for p in images.glob("*.png"))
    masks = work / "masks"
    masks.mkdir(parents=True, exist_ok=True)
    mask = cv2.imread(str(phantom_dir / "mask.png"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.erode(mask, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
    for n in names:
        cv2.imwrite(str(masks / f"{n}.png"), mask)
    db = work / "database.db"
    if db.exists():
        db.unlink()
    model, params = intr.colmap_params()
    params = list(params)
    params[2] += 0.5  # COLMAP puts pixel centres at +0.5, OpenCV (the phantom) at integers
    params[3] += 0.5
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = ",".join(f"{p:.10g}" for p in params)
    reader.mask_path = str(masks)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = 2
    ext.sift.max_num_features = 4096
    ext.sift.peak_threshold = 0.004
    pycolmap.extract_features(db, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = 8
    pairing.quadratic_overlap = False
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.num_threads = 2
    opts.random_seed = seed
    opts.multiple_models = False
    out = work / "sparse"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    recs = pycolmap.incremental_mapping(db, images, out, options=opts)
    if not recs:
        return {}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    centres = {}
    for img in rec.images.values():
        if img.has_pose:
            centres[img.name] = np.asarray(img.projection_center(), np.float64)
    return centres


def run_pipeline_sfm(phantom_dir: Path, work: Path, erode_px: int = 6) -> dict[str, np.ndarray]:
    """The product's own sfm stage (``pipeline.sfm.run``) on the phantom frames, laid out as the
    frames stage would (``images/``, ``masks/``, ``camera.yaml``)."""
    from pipeline.camera import load_intrinsics, save_intrinsics
    from pipeline.sfm import SfmConfig, run

    phantom_dir, work = Path(phantom_dir), Path(work)
    fdir = work / "frames"
    (fdir / "images").mkdir(parents=True, exist_ok=True)
    (fdir / "masks").mkdir(parents=True, exist_ok=True)
    mask = cv2.imread(str(phantom_dir / "mask.png"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.erode(mask, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
    for p in sorted((phantom_dir / "frames").glob("*.png")):
        shutil.copyfile(p, fdir / "images" / p.name)
        cv2.imwrite(str(fdir / "masks" / p.name), mask)
    save_intrinsics(fdir / "camera.yaml", load_intrinsics(phantom_dir / "intrinsics.yaml"))
    cfg = SfmConfig()
    cfg.min_registered_fraction = 0.0
    cfg.max_num_features = 4096  # plenty for 320x256 frames, and twice as fast
    cfg.sequential_overlap = 6
    res = run(cfg, frames_dir=fdir, out_dir=work / "sfm")
    import json

    cams = json.loads(res.cameras_path.read_text(encoding="utf-8"))
    return {f"{im['name']}.png": np.asarray(im["center"], np.float64) for im in cams["images"]}


def sfm_accuracy(phantom_dir: Path, work: Path, use_pipeline: bool = True) -> tuple[float, float, int]:
    """(registered fraction, RMS of the camera centres after a similarity fit in mm, n registered).

    Uses the product's sfm stage when it is importable (``use_pipeline``), else :func:`run_sfm`.
    """
    from pipeline.phantom import load_ground_truth

    gt = load_ground_truth(phantom_dir)
    try:
        import pipeline.sfm  # noqa: F401

        have_stage = use_pipeline
    except ImportError:
        have_stage = False
    centres = run_pipeline_sfm(phantom_dir, work) if have_stage else run_sfm(phantom_dir, work)
    names = [n for n in gt.names if n in centres]
    if len(names) < 3:
        return len(names) / len(gt.names), float("inf"), len(names)
    src = np.array([centres[n] for n in names])
    dst = np.array([gt.T_ct_from_camera[gt.names.index(n), :3, 3] for n in names])
    s, R, t = decompose_similarity(umeyama(src, dst))
    res = dst - (s * src @ R.T + t)
    rms = float(np.sqrt((res**2).sum(1).mean()))
    return len(names) / len(gt.names), rms, len(names)
