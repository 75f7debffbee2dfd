"""SfM stage: pycolmap SIFT (masked), sequential matching and incremental mapping.

The calibrated PINHOLE camera of the frames stage is shared by all images (``CameraMode.SINGLE``,
prior focal length set) and kept fixed in bundle adjustment by default. The mapper is tuned for
forward motion in a tube: a small initial triangulation angle and a large allowed forward
component of the initial baseline. Of the models COLMAP returns, the one with the most registered
images is kept; every keyframe outside it gets a reason.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.camera import load_intrinsics
from pipeline.errors import InputError, StageFailed
from pipeline.io_utils import atomic_dir, atomic_path, write_json
from pipeline.log import get_logger
from pipeline.sfm.config import SfmConfig

log = get_logger(__name__)


@dataclass
class SfmResult:
    """Outputs of the sfm stage."""

    model_dir: Path
    cameras_path: Path
    sparse_path: Path
    summary_path: Path
    registered: int = 0
    total: int = 0
    num_points: int = 0
    mean_reprojection_error_px: float = 0.0
    dropped: dict[str, str] = field(default_factory=dict)

    @property
    def registered_fraction(self) -> float:
        return self.registered / self.total if self.total else 0.0


def _frame_names(frames_dir: Path) -> list[str]:
    img_dir = frames_dir / "images"
    if not img_dir.is_dir():
        raise InputError(f"{img_dir} not found; run the frames stage first")
    names = sorted(p.name for p in img_dir.glob("*.png"))
    if len(names) < 2:
        raise InputError(f"{img_dir} holds {len(names)} keyframe(s); SfM needs at least 2 (run the frames stage)")
    return names


def _prepare_masks(frames_dir: Path, names: list[str], work: Path) -> Path | None:
    """COLMAP reads ``<mask_path>/<image name>.png`` (0 = ignore); copy the stage masks there."""
    src = frames_dir / "masks"
    if not src.is_dir():
        log.warning("no masks in %s; extracting features everywhere", src)
        return None
    dst = work / "masks"
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        m = src / name
        if not m.is_file():
            raise InputError(f"mask {m} missing; rerun the frames stage")
        shutil.copyfile(m, dst / f"{name}.png")
    return dst


def mapping_options(cfg: SfmConfig, pycolmap):
    """IncrementalPipelineOptions for forward motion in a tube with a fixed calibration."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_num_matches = cfg.min_num_matches
    opts.multiple_models = True
    opts.min_model_size = 3
    map_threads = 1 if cfg.deterministic else cfg.num_threads
    opts.num_threads = map_threads
    opts.random_seed = cfg.random_seed
    opts.extract_colors = True
    refine = cfg.refine_intrinsics
    opts.ba_refine_focal_length = refine
    opts.ba_refine_principal_point = refine
    opts.ba_refine_extra_params = False
    m = opts.mapper
    m.init_min_tri_angle = cfg.init_min_tri_angle_deg
    m.init_max_forward_motion = cfg.init_max_forward_motion
    m.init_min_num_inliers = max(30, 2 * cfg.min_num_matches)
    m.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
    m.abs_pose_refine_focal_length = refine
    m.abs_pose_refine_extra_params = False
    m.filter_min_tri_angle = cfg.min_tri_angle_deg
    m.ba_local_min_tri_angle = max(cfg.min_tri_angle_deg, 2.0)
    m.max_reg_trials = 5
    m.num_threads = map_threads
    m.random_seed = cfg.random_seed
    opts.mapper = m
    t = opts.triangulation
    t.min_angle = cfg.min_tri_angle_deg
    t.random_seed = cfg.random_seed
    opts.triangulation = t
    return opts


def pose_matrix(rigid) -> np.ndarray:
    """4x4 homogeneous matrix of a pycolmap ``Rigid3d``."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix())
    return T


def run(cfg: SfmConfig, *, frames_dir: Path, out_dir: Path) -> SfmResult:
    """Register the keyframes of ``frames_dir`` and write the largest COLMAP model.

    Args:
        cfg: stage configuration.
        frames_dir: output of the frames stage (``images/``, ``masks/``, ``camera.yaml``).
        out_dir: stage folder; receives ``model/``, ``cameras.json``, ``sparse.ply``, ``sfm.json``.

    Raises:
        StageFailed: mapping failed or registered fewer than ``min_registered_fraction``.
    """
    import pycolmap

    import logging

    if not log.isEnabledFor(logging.DEBUG):  # COLMAP's glog chatter only at -v
        pycolmap.logging.minloglevel = 1
    frames_dir, out_dir = Path(frames_dir), Path(out_dir)
    names = _frame_names(frames_dir)
    intr = load_intrinsics(frames_dir / "camera.yaml")
    if intr.model != "PINHOLE":
        raise InputError(f"{frames_dir / 'camera.yaml'}: expected the PINHOLE camera of the frames stage")
    out_dir.mkdir(parents=True, exist_ok=True)
    work = out_dir / "work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db_path = work / "database.db"
    mask_dir = _prepare_masks(frames_dir, names, work)

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    # camera.yaml uses the OpenCV convention (pixel centres at integers); COLMAP puts them at
    # i + 0.5, so its principal point is half a pixel larger
    reader.camera_params = ",".join(repr(float(v)) for v in (intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5))
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = 1 if cfg.deterministic else cfg.num_threads
    ext.use_gpu = False
    ext.sift.max_num_features = cfg.max_num_features
    ext.sift.peak_threshold = cfg.sift_peak_threshold
    log.info("sfm: extracting SIFT features of %d keyframes", len(names))
    pycolmap.extract_features(
        db_path,
        frames_dir / "images",
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=ext,
        device=pycolmap.Device.cpu,
    )
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = cfg.num_threads
    match.use_gpu = False
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = cfg.sequential_overlap
    pairing.quadratic_overlap = cfg.quadratic_overlap
    pairing.num_threads = cfg.num_threads
    log.info("sfm: sequential matching (overlap %d, quadratic %s)", cfg.sequential_overlap, cfg.quadratic_overlap)
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = cfg.random_seed  # COLMAP's default (-1) seeds from the clock
    pycolmap.match_sequential(db_path, matching_options=match, pairing_options=pairing,
                              verification_options=verify, device=pycolmap.Device.cpu)

    # feature and inlier-match statistics per image (inlier matches, not just verified pairs)
    db = pycolmap.Database.open(db_path)
    try:
        id_to_name = {img.image_id: img.name for img in db.read_all_images()}
        cams = db.read_all_cameras()
        keypoints = {id_to_name[i]: db.num_keypoints_for_image(i) for i in id_to_name}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    if len(cams) != 1 or not cams[0].has_prior_focal_length:
        log.warning("database has %d cameras (expected one calibrated camera)", len(cams))
    inlier_per_image = {n: 0 for n in names}
    best_pair = {n: 0 for n in names}
    good_pairs = 0
    total_inliers = 0
    for pid, k in zip(pair_ids, inliers):
        i1, i2 = pycolmap.pair_id_to_image_pair(pid)
        if k < cfg.min_num_matches:
            continue
        good_pairs += 1
        total_inliers += k
        for i in (i1, i2):
            n = id_to_name[i]
            inlier_per_image[n] += k
            best_pair[n] = max(best_pair[n], k)
    log.info("sfm: %d image pairs with >= %d inlier matches (%d inlier matches)", good_pairs, cfg.min_num_matches, total_inliers)
    if good_pairs == 0:
        raise StageFailed(
            "sfm",
            f"no keyframe pair has {cfg.min_num_matches} inlier matches ({sum(keypoints.values())} SIFT features in "
            f"{len(names)} frames): the video is textureless, black or without overlap; check the frames in "
            f"{frames_dir / 'images'} or lower sfm.sift_peak_threshold",
        )

    log.info("sfm: incremental mapping")
    maps_dir = work / "models"
    maps_dir.mkdir()
    models = pycolmap.incremental_mapping(db_path, frames_dir / "images", maps_dir, options=mapping_options(cfg, pycolmap))
    if not models:
        raise StageFailed(
            "sfm",
            f"incremental mapping found no initial pair ({good_pairs} matched pairs, best {max(best_pair.values())} "
            "inliers); the camera may not move enough between keyframes: use more frames or a larger stride",
        )
    sizes = {k: m.num_reg_images() for k, m in models.items()}
    best_key = max(sizes, key=lambda k: (sizes[k], models[k].num_points3D()))
    rec = models[best_key]
    reg_names = {rec.image(i).name: i for i in rec.reg_image_ids()}
    other_model = {}
    for k, m in models.items():
        if k != best_key:
            for i in m.reg_image_ids():
                other_model[m.image(i).name] = (k, sizes[k])
    dropped: dict[str, str] = {}
    for n in names:
        if n in reg_names:
            continue
        if keypoints.get(n, 0) < 50:
            dropped[n] = f"only {keypoints.get(n, 0)} SIFT features (texture-less, dark or blurred)"
        elif best_pair[n] == 0:
            dropped[n] = f"no neighbour with >= {cfg.min_num_matches} inlier matches ({keypoints[n]} features)"
        elif n in other_model:
            dropped[n] = f"registered in a separate, smaller model of {other_model[n][1]} images (the track broke)"
        else:
            dropped[n] = f"pose not estimated ({best_pair[n]} inlier matches with its best neighbour)"

    registered, total = len(reg_names), len(names)
    frac = registered / total
    images = []
    for n in sorted(reg_names):
        img = rec.image(reg_names[n])
        T = pose_matrix(img.cam_from_world())
        images.append({"name": Path(n).stem, "cam_from_world": T.tolist(), "center": (-T[:3, :3].T @ T[:3, 3]).tolist()})
    cam = rec.cameras[next(iter(rec.cameras))]
    summary = {
        "registered": registered,
        "total": total,
        "registered_fraction": frac,
        "num_models": len(models),
        "model_sizes": sorted(sizes.values(), reverse=True),
        "num_points3D": rec.num_points3D(),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "num_features": sum(keypoints.values()),
        "num_matched_pairs": good_pairs,
        "num_inlier_matches": total_inliers,
        "camera": {"model": cam.model_name, "params": list(map(float, cam.params))},
        "dropped": {Path(k).stem: v for k, v in dropped.items()},
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
    }
    log.info("sfm: registered %d of %d keyframes (%.0f %%), %d points", registered, total, 100 * frac, rec.num_points3D())

    with atomic_dir(out_dir / "model") as tmp:
        rec.write_binary(str(tmp))
    cameras_path = write_json(
        out_dir / "cameras.json",
        {
            "images": images,
            "registered": registered,
            "total": total,
            "dropped": summary["dropped"],
            "units": "sfm (arbitrary scale)",
        },
    )
    with atomic_path(out_dir / "sparse.ply") as tmp:
        rec.export_PLY(str(tmp))
    summary_path = write_json(out_dir / "sfm.json", summary)
    result = SfmResult(
        model_dir=out_dir / "model",
        cameras_path=cameras_path,
        sparse_path=out_dir / "sparse.ply",
        summary_path=summary_path,
        registered=registered,
        total=total,
        num_points=rec.num_points3D(),
        mean_reprojection_error_px=summary["mean_reprojection_error_px"],
        dropped=summary["dropped"],
    )
    if frac < cfg.min_registered_fraction:
        worst = "; ".join(f"{k}: {v}" for k, v in list(summary["dropped"].items())[:3])
        raise StageFailed(
            "sfm",
            f"registered {registered} of {total} keyframes ({100 * frac:.0f} % < {100 * cfg.min_registered_fraction:.0f} %); "
            f"e.g. {worst}. Details in {summary_path}",
        )
    return result
