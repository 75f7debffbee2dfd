"""SfM stage: masked SIFT and optical-flow tracks, geometric verification, incremental mapping.

Matching (``SfmConfig.matcher``):

* ``sift``: pycolmap SIFT inside the masks, matched over every pair (up to
  ``exhaustive_max_frames`` keyframes) or a sequential window;
* ``flow``: grid corners tracked by DIS optical flow (:mod:`pipeline.sfm.flow`), shared by all
  pairs of a frame so that COLMAP builds tracks over many frames;
* ``sift+flow``: both, as one keypoint list per image (SIFT first, then the flow keypoints).
  The raw matches of every pair are verified together by pycolmap (``verify_matches``), so a
  flow match counts only where it agrees with the epipolar geometry;
* ``auto`` (default): ``sift+flow`` where SIFT is sparse (real mucosa), ``sift`` where it is
  plentiful (the textured phantom, where flow matches are less exact than SIFT's).

The calibrated PINHOLE camera of the frames stage is shared by all images (``CameraMode.SINGLE``,
prior focal length set) and kept fixed in bundle adjustment by default (self-calibration drifts
on forward motion in a tube). The mapper is tuned for that motion: a small initial triangulation
angle and a large allowed forward component of the initial baseline. Each kept model is then
refined once more (``final_ba``): observations above ``final_max_error_px`` dropped, a global
bundle adjustment under a Cauchy loss (:func:`refine_model`).

COLMAP may return several models where the track breaks. Every model of at least
``min_fragment_frames`` images is kept as a *fragment*: ``fragments/<k>/`` holds its ``model/``,
``cameras.json`` and ``sparse.ply`` (k = 0 is the largest), and ``sfm.json`` lists them. The
largest fragment is also written at the top level (``model/``, ``cameras.json``, ``sparse.ply``)
for the stages that use one model. ``min_registered_fraction`` applies to all fragments together.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.camera import load_intrinsics
from pipeline.errors import InputError, StageFailed
from pipeline.io_utils import atomic_dir, atomic_path, write_json
from pipeline.log import get_logger
from pipeline.sfm import flow as flow_tracks
from pipeline.sfm.config import MATCHERS, SfmConfig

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
    fragments: list[dict] = field(default_factory=list)
    """One entry per kept model (largest first), as in ``sfm.json``."""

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


def refine_model(rec, cfg: SfmConfig, pycolmap) -> dict:
    """Final robust refinement of one model in place; returns what it changed.

    COLMAP's mapper ends with a global bundle adjustment under a squared loss that keeps every
    observation up to 4 px (``filter_max_reproj_error``). On real mucosa a few flow and SIFT
    observations that are off by 1-4 px (specular highlights that slide over the tissue, flow
    along weak gradients) then pull the poses. Here observations above ``final_max_error_px``
    are dropped, the model is bundle adjusted again under a Cauchy loss (residuals above
    ``final_loss_scale_px`` count less than squared), and observations that still reproject
    above the limit are dropped (the poses stay). Intrinsics stay fixed unless
    ``refine_intrinsics``; the gauge is fixed by two cameras, as in COLMAP's global BA.
    """
    before = {"observations": int(rec.compute_num_observations()), "points": int(rec.num_points3D()),
              "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error())}
    om = pycolmap.ObservationManager(rec)
    dropped = om.filter_points3D_with_large_reprojection_error(cfg.final_max_error_px, set(rec.point3D_ids()))
    config = pycolmap.BundleAdjustmentConfig()
    for i in rec.reg_image_ids():
        config.add_image(i)
    if not cfg.refine_intrinsics:
        for c in rec.cameras:
            config.set_constant_cam_intrinsics(c)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = cfg.refine_intrinsics
    opts.refine_principal_point = cfg.refine_intrinsics
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = cfg.final_loss_scale_px
    sol = opts.ceres.solver_options
    sol.max_num_iterations = 100
    # one thread sums in a fixed order: the same frames give the same poses (sfm.deterministic)
    sol.num_threads = 1 if cfg.deterministic else cfg.num_threads
    opts.ceres.solver_options = sol
    summary = pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    dropped += om.filter_points3D_with_large_reprojection_error(cfg.final_max_error_px, set(rec.point3D_ids()))
    return {
        "before": before,
        "observations_dropped": int(dropped),
        "observations": int(rec.compute_num_observations()),
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "converged": str(summary.termination_type).endswith("CONVERGENCE"),
    }


def pose_matrix(rigid) -> np.ndarray:
    """4x4 homogeneous matrix of a pycolmap ``Rigid3d``."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix())
    return T


def _sift_options(cfg: SfmConfig, pycolmap):
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = 1 if cfg.deterministic else cfg.num_threads
    ext.use_gpu = False
    ext.sift.max_num_features = cfg.max_num_features
    ext.sift.peak_threshold = cfg.sift_peak_threshold
    ext.sift.domain_size_pooling = cfg.sift_domain_size_pooling
    ext.sift.estimate_affine_shape = cfg.sift_affine_shape
    return ext


def image_pairs(n: int, cfg: SfmConfig) -> list[tuple[int, int]]:
    """Index pairs ``(i, j)``, ``i < j``, to match among ``n`` keyframes in temporal order.

    Every pair when ``n <= exhaustive_max_frames`` (a scope that comes back to a place it saw
    before overlaps with frames far apart in time), otherwise a sequential window of
    ``sequential_overlap`` frames (plus 2^k steps with ``quadratic_overlap``).
    """
    if n <= cfg.exhaustive_max_frames:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    pairs = set()
    for i in range(n):
        for k in range(1, cfg.sequential_overlap + 1):
            if i + k < n:
                pairs.add((i, i + k))
        if cfg.quadratic_overlap:
            k = 2
            while i + k < n:
                pairs.add((i, i + k))
                k *= 2
    return sorted(pairs)


def _read_gray_and_masks(frames_dir: Path, names: list[str]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    import cv2

    grays, masks = [], []
    for n in names:
        g = cv2.imread(str(frames_dir / "images" / n), cv2.IMREAD_GRAYSCALE)
        if g is None:
            raise InputError(f"cannot read keyframe {frames_dir / 'images' / n}; rerun the frames stage")
        grays.append(g)
        m = cv2.imread(str(frames_dir / "masks" / n), cv2.IMREAD_GRAYSCALE)
        masks.append(np.ones(g.shape, bool) if m is None else m > 127)
    return grays, masks


def _sift_density(db_path: Path, frames_dir: Path, names: list[str], pycolmap) -> float:
    """Median number of SIFT features per 1000 valid (mask) pixels over the keyframes."""
    import cv2

    db = pycolmap.Database.open(db_path)
    try:
        counts = {img.name: db.num_keypoints_for_image(img.image_id) for img in db.read_all_images()}
    finally:
        db.close()
    dens = []
    for n in names:
        m = cv2.imread(str(frames_dir / "masks" / n), cv2.IMREAD_GRAYSCALE)
        valid = int((m > 127).sum()) if m is not None else 0
        if valid == 0:
            g = cv2.imread(str(frames_dir / "images" / n), cv2.IMREAD_GRAYSCALE)
            valid = g.size if g is not None else 1
        dens.append(1000.0 * counts.get(n, 0) / valid)
    return float(np.median(dens)) if dens else 0.0


def _add_flow_matches(db, cfg: SfmConfig, tracks: flow_tracks.FlowTracks, ids: list[int], pairs: set[tuple[int, int]],
                      use_sift: bool) -> dict:
    """Append the flow keypoints after each image's SIFT keypoints and their matches to each pair."""
    offset = []
    for k, image_id in enumerate(ids):
        pts = tracks.keypoints[k].astype(np.float32) + 0.5  # COLMAP: pixel centres at +0.5
        # affine shape of an isotropic keypoint of the grid's scale (only x, y matter to the mapper)
        s = float(cfg.flow_grid_px) / 2
        flow_kp = np.zeros((len(pts), 6), np.float32)
        flow_kp[:, :2] = pts
        flow_kp[:, 2] = s
        flow_kp[:, 5] = s
        if use_sift and db.exists_keypoints(image_id):
            sift_kp = db.read_keypoints(image_id)
            if sift_kp.shape[1] != 6:
                full = np.zeros((len(sift_kp), 6), np.float32)
                full[:, :2] = sift_kp[:, :2]
                full[:, 2] = full[:, 5] = 1.0
                sift_kp = full
        else:
            sift_kp = np.zeros((0, 6), np.float32)
        offset.append(len(sift_kp))
        kp = np.concatenate([sift_kp, flow_kp]).astype(np.float32)
        if db.exists_keypoints(image_id):
            db.update_keypoints(image_id, kp)
        else:
            db.write_keypoints(image_id, kp)
    added = 0
    n = len(ids)
    for i in range(n):
        for j in range(i + 1, min(n, i + cfg.flow_window + 1)):
            m = tracks.matches(i, j)
            if len(m) < cfg.min_num_matches:
                continue
            m = m.astype(np.int64)
            m[:, 0] += offset[i]
            m[:, 1] += offset[j]
            a, b = ids[i], ids[j]
            old = np.zeros((0, 2), np.int64)
            if db.exists_matches(a, b):
                old = db.read_matches(a, b).astype(np.int64)
                db.delete_matches(a, b)
            db.write_matches(a, b, np.concatenate([old, m]).astype(np.uint32))
            pairs.add((i, j))
            added += len(m)
    return {"flow_raw_matches": added, "flow_mean_track_length": tracks.mean_track_length(),
            "flow_keypoints_per_frame": float(np.mean([len(k) for k in tracks.keypoints])),
            "flow_survival_median": float(np.median(tracks.survived)) if tracks.survived else 0.0,
            "flow_fb_error_median_px": _nanmedian(tracks.fb_error_px)}


def _nanmedian(x) -> float:
    """Median of the finite values: 0.0 for no values, NaN for no finite one (without numpy's
    all-NaN warning)."""
    a = np.asarray(x, np.float64)
    if a.size == 0:
        return 0.0
    a = a[np.isfinite(a)]
    return float(np.median(a)) if len(a) else float("nan")


def _write_model(rec, names_all: list[str], dropped: dict[str, str], folder: Path) -> tuple[Path, Path, list[dict]]:
    """``model/``, ``cameras.json`` and ``sparse.ply`` of one reconstruction into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    images = []
    reg = {rec.image(i).name: i for i in rec.reg_image_ids()}
    for n in sorted(reg):
        T = pose_matrix(rec.image(reg[n]).cam_from_world())
        images.append({"name": Path(n).stem, "cam_from_world": T.tolist(), "center": (-T[:3, :3].T @ T[:3, 3]).tolist()})
    with atomic_dir(folder / "model") as tmp:
        rec.write_binary(str(tmp))
    cameras_path = write_json(
        folder / "cameras.json",
        {
            "images": images,
            "registered": len(reg),
            "total": len(names_all),
            "dropped": {Path(k).stem: v for k, v in dropped.items() if k not in reg},
            "units": "sfm (arbitrary scale)",
        },
    )
    with atomic_path(folder / "sparse.ply") as tmp:
        rec.export_PLY(str(tmp))
    return cameras_path, folder / "sparse.ply", images


@dataclass
class _MatchStats:
    """Feature and inlier-match counts of the verified database."""

    keypoints: dict[str, int]
    """Keypoints per image name (SIFT and flow together)."""
    best_pair: dict[str, int]
    """Inlier matches of each image with its best neighbour (0: no pair above ``min_num_matches``)."""
    good_pairs: int
    """Pairs with at least ``min_num_matches`` inlier matches."""
    total_inliers: int
    """Inlier matches over those pairs."""


def run(cfg: SfmConfig, *, frames_dir: Path, out_dir: Path) -> SfmResult:
    """Register the keyframes of ``frames_dir``; write the largest model and every fragment.

    Args:
        cfg: stage configuration.
        frames_dir: output of the frames stage (``images/``, ``masks/``, ``camera.yaml``).
        out_dir: stage folder; receives ``model/``, ``cameras.json``, ``sparse.ply`` (largest
            model), ``fragments/<k>/`` (each kept model) and ``sfm.json``.

    Raises:
        StageFailed: mapping failed or all fragments together registered fewer than
            ``min_registered_fraction`` of the keyframes.
    """
    import pycolmap

    if cfg.matcher not in MATCHERS:
        raise InputError(f"sfm.matcher {cfg.matcher!r} is not one of {', '.join(MATCHERS)}")
    if not log.isEnabledFor(logging.DEBUG):  # COLMAP's glog chatter only at -v
        pycolmap.logging.minloglevel = 1
    frames_dir, out_dir = Path(frames_dir), Path(out_dir)
    names = _frame_names(frames_dir)
    intr = load_intrinsics(frames_dir / "camera.yaml")
    if intr.model != "PINHOLE":
        raise InputError(f"{frames_dir / 'camera.yaml'}: expected the PINHOLE camera of the frames stage")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    work = _fresh_work_dir(out_dir)
    db_path = work / "database.db"
    mask_dir = _prepare_masks(frames_dir, names, work)
    use_sift = cfg.matcher != "flow"

    _extract_features(cfg, pycolmap, db_path, frames_dir, names, intr, mask_dir, use_sift)
    timings["extract_s"] = time.perf_counter() - t0
    sift_density = _sift_density(db_path, frames_dir, names, pycolmap) if use_sift else None
    use_flow = _use_flow(cfg, sift_density)
    ids = _image_ids(db_path, names, pycolmap)
    verify = _verification_options(cfg, pycolmap)
    match_stats: dict = {}
    t = time.perf_counter()
    pairs = _match_sift(cfg, pycolmap, db_path, work, names, verify) if use_sift else set()
    timings["sift_match_s"] = time.perf_counter() - t
    if use_flow:
        t = time.perf_counter()
        match_stats = _match_flow(cfg, pycolmap, db_path, frames_dir, names, ids, pairs, use_sift)
        timings["flow_s"] = time.perf_counter() - t
    t = time.perf_counter()
    _verify_pairs(pycolmap, db_path, work, names, pairs, verify)
    timings["verify_s"] = time.perf_counter() - t
    used = "flow" if not use_sift else ("sift+flow" if use_flow else "sift")
    what = {"sift": "SIFT features", "flow": "flow-track features", "sift+flow": "features (SIFT + flow tracks)"}[used]
    stats = _match_statistics(cfg, pycolmap, db_path, frames_dir, names, what)

    log.info("sfm: incremental mapping")
    t = time.perf_counter()
    models = _incremental_mapping(cfg, pycolmap, db_path, frames_dir, work, stats)
    timings["mapping_s"] = time.perf_counter() - t
    order, kept = _order_and_keep(cfg, models)
    refined: dict[int, dict] = {}
    if cfg.final_ba:
        t = time.perf_counter()
        refined = _final_ba(cfg, pycolmap, models, kept)
        timings["final_ba_s"] = time.perf_counter() - t
    rec = models[kept[0]]
    member, dropped = _dropped_reasons(cfg, models, order, kept, names, stats, what)

    fragments = _write_fragments(models, kept, names, member, dropped, refined, out_dir)
    _log_fragments(cfg, models, order, kept, fragments)
    timings["total_s"] = time.perf_counter() - t0
    summary = _summary(cfg, models=models, order=order, kept=kept, names=names, member=member, dropped=dropped,
                       refined=refined, fragments=fragments, stats=stats, pairs=pairs, used=used,
                       sift_density=sift_density, match_stats=match_stats, timings=timings)
    return _write_main_model(cfg, rec, names, dropped, fragments, summary, out_dir)


def _fresh_work_dir(out_dir: Path) -> Path:
    """``out_dir/work``, emptied (COLMAP's database, masks and pair lists of this run)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    work = out_dir / "work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    return work


def _extract_features(cfg: SfmConfig, pycolmap, db_path: Path, frames_dir: Path, names: list[str], intr,
                      mask_dir: Path | None, use_sift: bool) -> None:
    """The images and the calibrated camera into a new database, with their SIFT features when ``use_sift``."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    # camera.yaml uses the OpenCV convention (pixel centres at integers); COLMAP puts them at
    # i + 0.5, so its principal point is half a pixel larger
    reader.camera_params = ",".join(repr(float(v)) for v in (intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5))
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    if use_sift:
        log.info("sfm: extracting SIFT features of %d keyframes", len(names))
        pycolmap.extract_features(
            db_path,
            frames_dir / "images",
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=_sift_options(cfg, pycolmap),
            device=pycolmap.Device.cpu,
        )
    else:  # flow only: the images and the camera without features
        pycolmap.Database.open(db_path).close()  # import_images wants an existing database
        pycolmap.import_images(db_path, frames_dir / "images", camera_mode=pycolmap.CameraMode.SINGLE,
                               image_names=names, options=reader)


def _use_flow(cfg: SfmConfig, sift_density: float | None) -> bool:
    """Whether optical-flow tracks are added: by ``cfg.matcher``, for ``auto`` by the SIFT density."""
    use_flow = "flow" in cfg.matcher
    if cfg.matcher == "auto":
        # flow tracks where SIFT is sparse (real mucosa ~3 per 1000 valid px at 640x360), SIFT alone
        # where it is plentiful (the demo phantom ~25): there the flow adds matches less exact than SIFT
        use_flow = sift_density < cfg.auto_flow_below_sift_per_kpx
        log.info("sfm: %.1f SIFT features per 1000 valid pixels: %s", sift_density,
                 "adding optical-flow tracks" if use_flow else "SIFT alone")
    return use_flow


def _image_ids(db_path: Path, names: list[str], pycolmap) -> list[int]:
    """The database image id of each keyframe, in the order of ``names``."""
    db = pycolmap.Database.open(db_path)
    try:
        name_to_id = {img.name: img.image_id for img in db.read_all_images()}
    finally:
        db.close()
    return [name_to_id[n] for n in names]


def _verification_options(cfg: SfmConfig, pycolmap):
    """Two-view geometry options: seeded RANSAC, at least ``min_num_matches`` inliers."""
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = cfg.random_seed  # COLMAP's default (-1) seeds from the clock
    verify.min_num_inliers = cfg.min_num_matches
    return verify


def matching_threads(cfg: SfmConfig) -> int:
    """Threads of COLMAP's CPU SIFT matcher: one when ``cfg.deterministic``.

    Threaded, the matcher now and then returns fewer matches for the pairs of one image: on the
    demo's identical keyframes, 1 run in 21 had pairs (17, 18) and (17, 19) with 143 and 169
    matches instead of 313 and 218, and camera centres 1e-3 apart. One thread gave the same
    matches in every run; it costs 2.6 s (5.2 against 2.6 s) on the 8,001 pairs of the
    127-frame real run (``benchmarks/real_run.md``), whose sfm stage takes 80-90 s.
    """
    return 1 if cfg.deterministic else cfg.num_threads


def _match_sift(cfg: SfmConfig, pycolmap, db_path: Path, work: Path, names: list[str], verify) -> set[tuple[int, int]]:
    """Raw SIFT matches of the :func:`image_pairs` into the database (verified later); returns the pairs."""
    pairs = set(image_pairs(len(names), cfg))
    pairs_path = work / "sift_pairs.txt"
    pairs_path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in sorted(pairs)), encoding="utf-8")
    match = pycolmap.FeatureMatchingOptions()
    match.num_threads = matching_threads(cfg)
    match.use_gpu = False
    match.skip_geometric_verification = True  # verified below, together with the flow matches
    imported = pycolmap.ImportedPairingOptions()
    imported.match_list_path = str(pairs_path)
    log.info("sfm: SIFT matching of %d image pairs", len(pairs))
    pycolmap.match_image_pairs(db_path, matching_options=match, pairing_options=imported,
                               verification_options=verify, device=pycolmap.Device.cpu)
    return pairs


def flow_track_options(cfg: SfmConfig) -> dict:
    """Keyword arguments of :func:`pipeline.sfm.flow.track` for the stage's ``flow_*`` settings."""
    return dict(grid_px=cfg.flow_grid_px, fb_max_px=cfg.flow_fb_max_px, min_eig=cfg.flow_min_eig,
                preset=cfg.flow_preset, finest_scale=None if cfg.flow_finest_scale < 0 else cfg.flow_finest_scale,
                refine_lk_px=cfg.flow_refine_lk_px, min_ncc=cfg.flow_min_ncc, min_agreeing=cfg.flow_min_agreeing,
                min_survival=cfg.flow_min_survival, overlap_fb_px=cfg.flow_overlap_fb_px,
                max_track_frames=cfg.flow_max_track_frames, fill_masked_px=cfg.flow_fill_masked_px,
                anchor_lk_px=cfg.flow_anchor_lk_px, anchor_max_shift_px=cfg.flow_anchor_max_shift_px,
                anchor_renew=cfg.flow_anchor_renew, refine_gain=cfg.flow_refine_gain,
                refine_blur_px=cfg.flow_refine_blur_px)


def _match_flow(cfg: SfmConfig, pycolmap, db_path: Path, frames_dir: Path, names: list[str], ids: list[int],
                pairs: set[tuple[int, int]], use_sift: bool) -> dict:
    """Optical-flow tracks through the keyframes, added to the database (and ``pairs``); returns their statistics."""
    log.info("sfm: optical-flow tracks through %d keyframes", len(names))
    grays, masks = _read_gray_and_masks(frames_dir, names)
    tracks = flow_tracks.track(grays, masks, **flow_track_options(cfg))
    del grays, masks
    db = pycolmap.Database.open(db_path)
    try:
        return _add_flow_matches(db, cfg, tracks, ids, pairs, use_sift)
    finally:
        db.close()


def _verify_pairs(pycolmap, db_path: Path, work: Path, names: list[str], pairs: set[tuple[int, int]], verify) -> None:
    """Geometric verification of the raw (SIFT and flow) matches of every pair together."""
    verify_path = work / "pairs.txt"
    verify_path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in sorted(pairs)), encoding="utf-8")
    log.info("sfm: geometric verification of %d image pairs", len(pairs))
    pycolmap.verify_matches(db_path, verify_path, options=verify)


def _match_statistics(cfg: SfmConfig, pycolmap, db_path: Path, frames_dir: Path, names: list[str],
                      what: str) -> _MatchStats:
    """Feature and inlier-match counts per image; StageFailed when no pair has enough inliers."""
    # inlier matches, not just verified pairs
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
            best_pair[n] = max(best_pair[n], k)
    log.info("sfm: %d image pairs with >= %d inlier matches (%d inlier matches)", good_pairs, cfg.min_num_matches, total_inliers)
    if good_pairs == 0:
        raise StageFailed(
            "sfm",
            f"no keyframe pair has {cfg.min_num_matches} inlier matches ({sum(keypoints.values())} {what} in "
            f"{len(names)} frames): the video is textureless, black or without overlap; check the frames in "
            f"{frames_dir / 'images'} or lower sfm.sift_peak_threshold",
        )
    return _MatchStats(keypoints=keypoints, best_pair=best_pair, good_pairs=good_pairs, total_inliers=total_inliers)


def _incremental_mapping(cfg: SfmConfig, pycolmap, db_path: Path, frames_dir: Path, work: Path,
                         stats: _MatchStats) -> dict:
    """COLMAP's incremental mapper on the verified database; StageFailed when it finds no model."""
    maps_dir = work / "models"
    maps_dir.mkdir()
    models = pycolmap.incremental_mapping(db_path, frames_dir / "images", maps_dir, options=mapping_options(cfg, pycolmap))
    if not models:
        raise StageFailed(
            "sfm",
            f"incremental mapping found no initial pair ({stats.good_pairs} matched pairs, best "
            f"{max(stats.best_pair.values())} inliers); the camera may not move enough between keyframes: use more "
            "frames or a larger stride",
        )
    return models


def _order_and_keep(cfg: SfmConfig, models: dict) -> tuple[list[int], list[int]]:
    """Model keys largest first, and those kept as fragments (at least ``min_fragment_frames``, else the largest)."""
    # largest first; ties by points, then by the first image name (a stable order for reruns)
    order = sorted(models, key=lambda k: (-models[k].num_reg_images(), -models[k].num_points3D(),
                                          min(models[k].image(i).name for i in models[k].reg_image_ids())))
    kept = [k for k in order if models[k].num_reg_images() >= cfg.min_fragment_frames] or order[:1]
    return order, kept


def _final_ba(cfg: SfmConfig, pycolmap, models: dict, kept: list[int]) -> dict[int, dict]:
    """The final robust bundle adjustment (:func:`refine_model`) of each kept model; its report by model key."""
    refined = {k: refine_model(models[k], cfg, pycolmap) for k in kept}
    log.info("sfm: final robust bundle adjustment of %d model(s): %d of %d observations above %.1f px dropped",
             len(kept), sum(r["observations_dropped"] for r in refined.values()),
             sum(r["before"]["observations"] for r in refined.values()), cfg.final_max_error_px)
    return refined


def _dropped_reasons(cfg: SfmConfig, models: dict, order: list[int], kept: list[int], names: list[str],
                     stats: _MatchStats, what: str) -> tuple[dict[str, int], dict[str, str]]:
    """Fragment of each registered keyframe, and why each keyframe is outside the largest model."""
    rec = models[kept[0]]
    member: dict[str, int] = {}
    for f, k in enumerate(kept):
        for i in models[k].reg_image_ids():
            member.setdefault(models[k].image(i).name, f)
    small = {}
    for k in order:
        if k not in kept:
            for i in models[k].reg_image_ids():
                small.setdefault(models[k].image(i).name, models[k].num_reg_images())
    reg_names = {rec.image(i).name for i in rec.reg_image_ids()}
    keypoints, best_pair = stats.keypoints, stats.best_pair
    dropped: dict[str, str] = {}  # keyframes outside the largest model
    for n in names:
        if n in reg_names:
            continue
        if n in member:
            f = member[n]
            dropped[n] = (f"registered in fragment {f}, a separate, smaller model of "
                          f"{models[kept[f]].num_reg_images()} images (the track broke)")
        elif n in small:
            dropped[n] = (f"registered in a separate model of {small[n]} images, below "
                          f"sfm.min_fragment_frames {cfg.min_fragment_frames} (the track broke)")
        elif keypoints.get(n, 0) < 50:
            dropped[n] = f"only {keypoints.get(n, 0)} {what} (texture-less, dark or blurred)"
        elif best_pair[n] == 0:
            dropped[n] = f"no neighbour with >= {cfg.min_num_matches} inlier matches ({keypoints[n]} {what})"
        else:
            dropped[n] = f"pose not estimated ({best_pair[n]} inlier matches with its best neighbour)"
    return member, dropped


def _write_fragments(models: dict, kept: list[int], names: list[str], member: dict[str, int],
                     dropped: dict[str, str], refined: dict[int, dict], out_dir: Path) -> list[dict]:
    """``fragments/<k>/`` of each kept model; their ``sfm.json`` entries."""
    fragments = []
    for f, k in enumerate(kept):
        m = models[k]
        fdir = out_dir / "fragments" / str(f)
        frag_dropped = {n: (dropped.get(n) or f"registered in fragment {member[n]}") for n in names
                        if n not in {m.image(i).name for i in m.reg_image_ids()}}
        _write_model(m, names, frag_dropped, fdir)
        frag_names = sorted(Path(m.image(i).name).stem for i in m.reg_image_ids())
        fragments.append({
            "id": f,
            "path": f"fragments/{f}",
            "frames": frag_names,
            "registered": m.num_reg_images(),
            "points": m.num_points3D(),
            "mean_reprojection_error_px": float(m.compute_mean_reprojection_error()),
            "mean_track_length": float(m.compute_mean_track_length()),
            "final_ba": refined.get(k),
        })
    return fragments


def _log_fragments(cfg: SfmConfig, models: dict, order: list[int], kept: list[int], fragments: list[dict]) -> None:
    """Log the models dropped as too small, and warn where the track broke into several fragments."""
    extra = sorted(models[k].num_reg_images() for k in order if k not in kept)
    if extra:
        log.info("sfm: %d model(s) below min_fragment_frames %d dropped (sizes %s)", len(extra), cfg.min_fragment_frames, extra)
    if len(kept) > 1:
        log.warning("sfm: the track broke into %d fragments of %s images; the largest is the main model",
                    len(kept), ", ".join(str(fr["registered"]) for fr in fragments))


def _summary(cfg: SfmConfig, *, models: dict, order: list[int], kept: list[int], names: list[str],
             member: dict[str, int], dropped: dict[str, str], refined: dict[int, dict], fragments: list[dict],
             stats: _MatchStats, pairs: set[tuple[int, int]], used: str, sift_density: float | None,
             match_stats: dict, timings: dict[str, float]) -> dict:
    """The content of ``sfm.json``; logs the registration figures."""
    rec = models[kept[0]]
    registered, total = len({rec.image(i).name for i in rec.reg_image_ids()}), len(names)
    registered_all = len(member)
    cam = rec.cameras[next(iter(rec.cameras))]
    summary = {
        "registered": registered,
        "total": total,
        "registered_fraction": registered / total,
        "registered_in_fragments": registered_all,
        "registered_in_fragments_fraction": registered_all / total,
        "num_models": len(models),
        "model_sizes": [models[k].num_reg_images() for k in order],
        "num_points3D": rec.num_points3D(),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "final_ba": refined.get(kept[0]),
        "num_features": sum(stats.keypoints.values()),
        "num_verified_pairs_tried": len(pairs),
        "num_matched_pairs": stats.good_pairs,
        "num_inlier_matches": stats.total_inliers,
        "matching": {"matcher": cfg.matcher, "used": used, "sift_per_1000_valid_px": sift_density, **match_stats},
        "camera": {"model": cam.model_name, "params": list(map(float, cam.params))},
        "fragments": fragments,
        "dropped": {Path(k).stem: v for k, v in dropped.items()},
        "timings": timings,
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
    }
    log.info("sfm: registered %d of %d keyframes (%.0f %%) in the largest model, %d in %d fragment(s), %d points, "
             "mean track length %.2f", registered, total, 100 * registered / total, registered_all, len(kept),
             rec.num_points3D(), summary["mean_track_length"])
    return summary


def _write_main_model(cfg: SfmConfig, rec, names: list[str], dropped: dict[str, str], fragments: list[dict],
                      summary: dict, out_dir: Path) -> SfmResult:
    """The largest model at the top level and ``sfm.json``; StageFailed when the fragments register too few."""
    # the largest fragment also at the top level (the layout of a single-model run)
    cameras_path, sparse_path, _ = _write_model(rec, names, dropped, out_dir)
    summary_path = write_json(out_dir / "sfm.json", summary)
    result = SfmResult(
        model_dir=out_dir / "model",
        cameras_path=cameras_path,
        sparse_path=sparse_path,
        summary_path=summary_path,
        registered=summary["registered"],
        total=summary["total"],
        num_points=rec.num_points3D(),
        mean_reprojection_error_px=summary["mean_reprojection_error_px"],
        dropped=summary["dropped"],
        fragments=fragments,
    )
    frac_all = summary["registered_in_fragments_fraction"]
    if frac_all < cfg.min_registered_fraction:
        worst = "; ".join(f"{k}: {v}" for k, v in list(summary["dropped"].items())[:3])
        raise StageFailed(
            "sfm",
            f"registered {summary['registered_in_fragments']} of {summary['total']} keyframes ({100 * frac_all:.0f} % < "
            f"{100 * cfg.min_registered_fraction:.0f} %) in {len(fragments)} fragment(s); "
            f"e.g. {worst}. Details in {summary_path}",
        )
    return result
