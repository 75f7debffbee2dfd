"""The ``tracker`` stage: tracker poses of the keyframes -> metric scale, consistency, CT prior.

Frames (all rigid, mm unless named otherwise):
- ``T_tracker_from_sensor``: a row of the tracker CSV (the sensor on the endoscope);
- ``T_sensor_from_camera``: the hand-eye calibration (``--hand-eye``), OpenCV camera axes;
- ``T_ct_from_tracker``: the tracker registered to the CT, e.g. with fiducials (``--ct-from-tracker``);
- ``cloud``: the SfM/dense frame (arbitrary scale); ``T_tracker_from_cloud`` is the fitted similarity.

Writes into the stage folder ``tracker/``:
- ``tracker.json``: the summary (matching, scale in mm per SfM unit, residuals, inliers, whether
  the tracker agrees with the images, and why not);
- ``cameras_tracked.json``: per keyframe the tracked ``T_tracker_from_camera`` and its residuals;
- ``T_tracker_from_cloud.json``: the similarity (scale included);
- ``prior.json`` (when ``T_ct_from_tracker`` is given and the tracker is trusted):
  ``T_ct_from_cloud = T_ct_from_tracker @ T_tracker_from_cloud`` and its tolerance;
- ``fragments/<k>/`` for each further SfM fragment k >= 1 (``sfm.json["fragments"]``): the same
  ``T_tracker_from_cloud.json``, ``cameras_tracked.json`` and ``prior.json``, fitted on that
  fragment's own keyframes (each fragment has its own SfM frame and scale); its summary is in
  ``tracker.json["fragments"]``. A fragment the tracker does not fit is listed with its problems
  and gets no prior (its registration searches automatically).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import decompose_similarity
from pipeline.io_utils import read_json, write_json
from pipeline.log import get_logger
from pipeline.nav.config import TrackerConfig
from pipeline.nav.fit import fit_tracker_similarity
from pipeline.nav.match import match_frames
from pipeline.nav.tracker_io import read_rigid, read_tracker_csv

log = get_logger(__name__)


@dataclass
class TrackerResult:
    """Outputs of the ``tracker`` stage."""

    summary_path: Path
    trusted: bool
    scale_mm_per_unit: float
    rms_mm: float
    prior_path: Path | None
    fragment_priors: dict[int, Path] = field(default_factory=dict)
    """Prior of each further SfM fragment k >= 1 that the tracker fits (``fragments/<k>/prior.json``)."""


def video_frame_rate(source: Path | None) -> float:
    """Frame rate of a video file (0 when unknown or a folder of images)."""
    if source is None or not Path(source).is_file():
        return 0.0
    import cv2

    cap = cv2.VideoCapture(str(source))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS)) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return fps if np.isfinite(fps) and fps > 0 else 0.0


def keyframe_cameras(frames_dir: Path, sfm_dir: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, source frame indices (M,), T_world_from_cam (M,4,4)) of the registered keyframes."""
    cams = read_json(Path(sfm_dir) / "cameras.json")
    index: dict[str, int] = {}
    if (Path(frames_dir) / "frames.json").is_file():
        frames_info = read_json(Path(frames_dir) / "frames.json")
        index = {Path(str(r["name"])).stem: int(r["source_index"]) for r in frames_info.get("frames", [])
                 if isinstance(r, dict) and "source_index" in r}
    names, src, T = [], [], []
    for im in cams["images"]:
        stem = Path(im["name"]).stem
        if stem not in index:
            # no frames stage (an imported COLMAP model): the digits of the image name are its index
            digits = "".join(ch for ch in stem if ch.isdigit())
            if not digits:
                continue
            index[stem] = int(digits)
        cfw = np.asarray(im["cam_from_world"], np.float64).reshape(4, 4)
        wfc = np.eye(4)
        wfc[:3, :3] = cfw[:3, :3].T
        wfc[:3, 3] = -cfw[:3, :3].T @ cfw[:3, 3]
        names.append(stem)
        src.append(index[stem])
        T.append(wfc)
    return names, np.asarray(src, np.int64), np.asarray(T, np.float64).reshape(-1, 4, 4)


def video_frame_count(source: Path | None) -> int:
    """Number of frames of a video file (0 when unknown), or of images in a folder."""
    if source is None or not Path(source).exists():
        return 0
    from pipeline.io.video import FrameSource

    try:
        src = FrameSource(Path(source))
    except InputError:
        return 0
    return src.frame_count


def check_files(cfg: TrackerConfig, poses: Path, hand_eye: Path | None = None, ct_from_tracker: Path | None = None,
                source: Path | None = None) -> None:
    """Read the tracker files once up front, so that a bad file (or clocks that cannot overlap with
    the video's) fails before the long stages run; :class:`InputError` naming the file."""
    trk = read_tracker_csv(poses, cfg.units)
    if hand_eye:
        read_rigid(hand_eye, "hand-eye", trk.units)
    if ct_from_tracker:
        read_rigid(ct_from_tracker, "T_ct_from_tracker", trk.units)
    n = video_frame_count(source)
    if n <= 0:
        return
    if trk.key_kind == "frame":
        if trk.keys[-1] < 0 or trk.keys[0] > n - 1:
            raise InputError(f"tracker file {trk.path}: the clocks do not overlap: it covers frames "
                             f"{int(trk.keys[0])}..{int(trk.keys[-1])} but {source} has frames 0..{n - 1}")
        return
    fps = cfg.frame_rate_hz if cfg.frame_rate_hz > 0 else video_frame_rate(source)
    if fps <= 0:
        return
    t0, t1 = cfg.time_offset_s, cfg.time_offset_s + (n - 1) / fps
    if trk.keys[-1] < t0 or trk.keys[0] > t1:
        raise InputError(f"tracker file {trk.path}: the clocks do not overlap: it covers t=[{trk.keys[0]:.3f}, "
                         f"{trk.keys[-1]:.3f}] s but the video {source} spans [{t0:.3f}, {t1:.3f}] s on the tracker clock "
                         f"(tracker.time_offset_s={cfg.time_offset_s:g}); set tracker.time_offset_s to the tracker time "
                         "of video frame 0")


def _fit_matched(cfg: TrackerConfig, m, T_sensor_from_camera: np.ndarray, T_world_from_cam: np.ndarray,
                 **kw) -> tuple[np.ndarray, object]:
    """(tracked camera poses ``T_tracker_from_camera`` of the matched keyframes, the robust similarity
    fit of their SfM poses to them); raises ``ValueError`` when the fit fails."""
    T_trk_cam = m.T_tracker_from_sensor @ T_sensor_from_camera
    w = T_world_from_cam[m.indices]
    fit = fit_tracker_similarity(w[:, :3, 3], w[:, :3, :3], T_trk_cam[:, :3, 3], T_trk_cam[:, :3, :3],
                                 accuracy_mm=cfg.accuracy_mm, accuracy_deg=cfg.accuracy_deg, outlier_k=cfg.outlier_k, **kw)
    return T_trk_cam, fit


def _fit_cost(cfg: TrackerConfig, trk, src, fps, offset, T_sensor_from_camera, T_world_from_cam) -> tuple[float, int]:
    """Median normalised residual (position and angle) of the fit at one clock offset, and frames used."""
    m = match_frames(trk, src, mode="timestamp", frame_rate_hz=fps, time_offset_s=offset, max_gap_s=cfg.max_gap_s)
    if len(m.indices) < max(3, cfg.min_matched_fraction * len(src)):
        return float("inf"), len(m.indices)
    try:
        _, fit = _fit_matched(cfg, m, T_sensor_from_camera, T_world_from_cam, max_rounds=2)
    except ValueError:
        return float("inf"), len(m.indices)
    e = (fit.position_residual_mm / cfg.accuracy_mm) ** 2 + (fit.rotation_residual_deg / cfg.accuracy_deg) ** 2
    return float(np.median(e)), len(m.indices)


def estimate_time_offset(cfg: TrackerConfig, trk, src, fps, T_sensor_from_camera, T_world_from_cam) -> tuple[float, dict]:
    """The clock offset within ``time_offset_s +- time_offset_search_s`` that fits the images best.

    A coarse grid (10 ms, or 1/40 of the range when coarser) then a 1 ms grid around its best;
    returns the offset and a record (best cost, the cost at the stated offset, grid).
    """
    if not fps > 0:
        raise InputError("estimating the tracker's clock offset needs the video's frame rate; set tracker.frame_rate_hz")
    half = cfg.time_offset_search_s
    step = max(0.01, half / 40)
    grid = cfg.time_offset_s + np.arange(-half, half + 0.5 * step, step)
    costs = [_fit_cost(cfg, trk, src, fps, o, T_sensor_from_camera, T_world_from_cam)[0] for o in grid]
    best = float(grid[int(np.argmin(costs))])
    fine = best + np.arange(-step, step + 0.0005, 0.001)
    fine_costs = [_fit_cost(cfg, trk, src, fps, o, T_sensor_from_camera, T_world_from_cam)[0] for o in fine]
    k = int(np.argmin(fine_costs))
    stated = _fit_cost(cfg, trk, src, fps, cfg.time_offset_s, T_sensor_from_camera, T_world_from_cam)[0]
    if not np.isfinite(fine_costs[k]):
        raise InputError(f"tracker file {trk.path}: no clock offset within +-{half:g} s of tracker.time_offset_s="
                         f"{cfg.time_offset_s:g} matches enough keyframes; set tracker.time_offset_s")
    log.info("tracker: clock offset %.3f s (stated %.3f s; median normalised residual %.3g, at the stated offset %.3g)",
             fine[k], cfg.time_offset_s, fine_costs[k], stated)
    return float(fine[k]), {"stated_s": cfg.time_offset_s, "estimated_s": float(fine[k]), "searched_s": half,
                            "cost": float(fine_costs[k]), "cost_at_stated": stated}


def prior_tolerance(cfg: TrackerConfig, fit_rms_mm: float, fit_rotation_deg: float, scale_std_rel: float) -> dict:
    """Tolerance of the prior: three times the stated accuracy of ``T_ct_from_tracker`` plus the fit's own error."""
    return {
        "translation_mm": float(3.0 * (cfg.ct_from_tracker_accuracy_mm + fit_rms_mm)),
        "rotation_deg": float(3.0 * (cfg.ct_from_tracker_accuracy_deg + fit_rotation_deg)),
        # a ratio >= 1: the scale may be off by this factor either way
        "scale_ratio": float(1.0 + max(5.0 * scale_std_rel, 0.02)),
    }


def _check_overlap(cfg: TrackerConfig, trk, m, names: list[str], src: np.ndarray, fps: float) -> None:
    """Refuse (:class:`InputError`) when too few keyframes found a tracker pose: the clocks do not overlap."""
    if len(m.indices) / len(names) >= cfg.min_matched_fraction and len(m.indices) >= 3:
        return
    if trk.key_kind == "time":
        t_frames = cfg.time_offset_s + src / fps
        span = (f"covers t=[{trk.keys[0]:.3f}, {trk.keys[-1]:.3f}] s but the keyframes are at "
                f"[{t_frames.min():.3f}, {t_frames.max():.3f}] s on the tracker clock "
                f"(tracker.time_offset_s={cfg.time_offset_s:g}, {fps:g} frames/s); set tracker.time_offset_s "
                "to the tracker time of video frame 0")
    else:
        span = (f"covers frames {int(trk.keys[0])}..{int(trk.keys[-1])} but the keyframes are source frames "
                f"{int(src.min())}..{int(src.max())}")
    raise InputError(f"tracker file {trk.path}: the clocks do not overlap: it {span} "
                     f"({len(m.indices)} of {len(names)} keyframes matched)")


def _fit_problems(cfg: TrackerConfig, fit, inlier_frac: float) -> list[str]:
    """Why the fitted similarity is not trusted (empty: trusted)."""
    problems = []
    if fit.rms_mm > cfg.max_residual_mm:
        problems.append(f"camera centres disagree with the images by {fit.rms_mm:.2f} mm RMS (> tracker.max_residual_mm "
                        f"{cfg.max_residual_mm:g})")
    if fit.median_rotation_deg > cfg.max_rotation_residual_deg:
        problems.append(f"orientations disagree by {fit.median_rotation_deg:.2f} deg median (> "
                        f"tracker.max_rotation_residual_deg {cfg.max_rotation_residual_deg:g}); check the hand-eye file")
    if inlier_frac < cfg.min_inlier_fraction:
        problems.append(f"only {100 * inlier_frac:.0f} % of the keyframes are inliers (< {100 * cfg.min_inlier_fraction:.0f} %)")
    return problems


def _write_cameras_tracked(path: Path, names: list[str], src: np.ndarray, indices, T_tracker_from_camera: np.ndarray,
                           fit) -> Path:
    """``cameras_tracked.json``: per matched keyframe its tracked camera pose (mm) and fit residuals."""
    return write_json(path, {
        "convention": "T_tracker_from_camera = T_tracker_from_sensor @ T_sensor_from_camera; OpenCV camera axes; mm",
        "frames": [{"name": names[k], "source_index": int(src[k]), "T_tracker_from_camera": T_tracker_from_camera[j],
                    "position_residual_mm": float(fit.position_residual_mm[j]),
                    "rotation_residual_deg": float(fit.rotation_residual_deg[j]), "inlier": bool(fit.inliers[j])}
                   for j, k in enumerate(indices)],
    })


def _fit_outputs(cfg: TrackerConfig, fit, names: list[str], src: np.ndarray, m, T_trk_cam: np.ndarray,
                 T_ct_from_tracker: np.ndarray | None, out_dir: Path) -> tuple[dict, dict | None, Path | None]:
    """Judge one fitted similarity and write its files into ``out_dir``.

    Returns (the summary fields of the fit, from ``scale_mm_per_unit`` to ``T_tracker_from_cloud``;
    the ``prior`` record, None without ``T_ct_from_tracker``; ``prior.json``, None when not made).
    """
    inlier_frac = float(fit.inliers.mean())
    problems = _fit_problems(cfg, fit, inlier_frac)
    trusted = not problems
    s = decompose_similarity(fit.T_tracker_from_sfm)[0]
    fields = {
        "scale_mm_per_unit": s,
        "scale_std_rel": fit.scale_std_rel,
        "residual_rms_mm": fit.rms_mm,
        "residual_max_mm": float(fit.position_residual_mm[fit.inliers].max()),
        "rotation_residual_median_deg": fit.median_rotation_deg,
        "inliers": int(fit.inliers.sum()),
        "inlier_fraction": inlier_frac,
        "outliers": [names[m.indices[i]] for i in np.flatnonzero(~fit.inliers)],
        "trusted": trusted,
        "problems": problems,
        "T_tracker_from_cloud": fit.T_tracker_from_sfm,
    }
    write_json(out_dir / "T_tracker_from_cloud.json", {"T_tracker_from_cloud": fit.T_tracker_from_sfm, "scale_mm_per_unit": s,
                                                       "trusted": trusted})
    _write_cameras_tracked(out_dir / "cameras_tracked.json", names, src, m.indices, T_trk_cam, fit)
    prior, prior_path = None, None
    if T_ct_from_tracker is not None:
        T_prior = T_ct_from_tracker @ fit.T_tracker_from_sfm
        tol = prior_tolerance(cfg, fit.rms_mm, fit.median_rotation_deg, fit.scale_std_rel)
        prior = {"T_ct_from_cloud": T_prior, "tolerance": tol, "used": bool(trusted and cfg.use_prior)}
        if trusted and cfg.use_prior:
            prior_path = write_json(out_dir / "prior.json", {"T_ct_from_cloud": T_prior, "tolerance": tol,
                                                             "source": "T_ct_from_tracker @ T_tracker_from_cloud"})
    return fields, prior, prior_path


def fragment_dirs(sfm_dir: Path) -> list[tuple[int, Path]]:
    """(id, folder) of the further SfM fragments k >= 1 that ``sfm.json`` lists with a ``cameras.json``."""
    info = Path(sfm_dir) / "sfm.json"
    listed = (read_json(info).get("fragments") or []) if info.is_file() else []
    out = []
    for f in listed:
        if isinstance(f, dict) and int(f.get("id", 0)) >= 1 and (Path(sfm_dir) / str(f["path"]) / "cameras.json").is_file():
            out.append((int(f["id"]), Path(sfm_dir) / str(f["path"])))
    return out


def _fit_fragment(cfg: TrackerConfig, trk, fid: int, fdir: Path, frames_dir: Path, fps: float, offset: float,
                  T_sensor_from_camera: np.ndarray, T_ct_from_tracker: np.ndarray | None,
                  out_dir: Path) -> tuple[dict, Path | None]:
    """Fit fragment ``fid``'s own ``T_tracker_from_cloud`` (its keyframes, the clock offset of model 0)
    with the trust checks of model 0; a fragment that cannot be fitted is reported, never raised."""
    names, src, wfc_all = keyframe_cameras(frames_dir, fdir)
    entry: dict = {"id": fid, "path": f"fragments/{fid}", "keyframes_registered": len(names)}
    m = match_frames(trk, src, mode=cfg.match, frame_rate_hz=fps, time_offset_s=offset, max_gap_s=cfg.max_gap_s)
    entry.update(keyframes_matched=int(len(m.indices)), unmatched={names[i]: why for i, why in m.unmatched.items()})
    need = max(3, cfg.min_matched_fraction * len(names))
    if len(m.indices) < need:
        entry.update(trusted=False, problems=[f"{len(m.indices)} of {len(names)} keyframes matched a tracker pose "
                                              f"(< 3 or tracker.min_matched_fraction {cfg.min_matched_fraction:g})"])
        return entry, None
    try:
        T_trk_cam, fit = _fit_matched(cfg, m, T_sensor_from_camera, wfc_all)
    except ValueError as exc:
        entry.update(trusted=False, problems=[f"the similarity fit failed: {exc}"])
        return entry, None
    fields, prior, prior_path = _fit_outputs(cfg, fit, names, src, m, T_trk_cam, T_ct_from_tracker, out_dir)
    entry.update(fields)
    if prior is not None:
        entry["prior"] = prior
    if fields["trusted"]:
        log.info("tracker: fragment %d: %d of %d keyframes matched, scale %.5g mm/unit, residual %.3f mm RMS%s", fid,
                 len(m.indices), len(names), fields["scale_mm_per_unit"], fit.rms_mm, ", prior written" if prior_path else "")
    else:
        log.warning("tracker: fragment %d NOT trusted (%s); it registers without a prior", fid, "; ".join(fields["problems"]))
    return entry, prior_path


def run(
    cfg: TrackerConfig,
    *,
    frames_dir: Path,
    sfm_dir: Path,
    poses: Path,
    out_dir: Path,
    hand_eye: Path | None = None,
    ct_from_tracker: Path | None = None,
    source: Path | None = None,
) -> TrackerResult:
    """Match the tracker's poses to the registered keyframes and fit the metric similarity.

    Raises:
        InputError: unreadable files, a non-rigid 4x4, or clocks that do not overlap.
    """
    out_dir = Path(out_dir)
    trk = read_tracker_csv(poses, cfg.units)
    units = trk.units
    T_sensor_from_camera = read_rigid(hand_eye, "hand-eye", units) if hand_eye else np.eye(4)
    T_ct_from_tracker = read_rigid(ct_from_tracker, "T_ct_from_tracker", units) if ct_from_tracker else None
    names, src, T_world_from_cam = keyframe_cameras(frames_dir, sfm_dir)
    if len(names) < 3:
        raise InputError(f"{sfm_dir / 'cameras.json'} has {len(names)} registered keyframes; the tracker fit needs 3")
    fps = cfg.frame_rate_hz if cfg.frame_rate_hz > 0 else video_frame_rate(source)
    offset, offset_search = cfg.time_offset_s, None
    if cfg.time_offset_search_s > 0 and trk.key_kind == "time" and cfg.match != "index":
        offset, offset_search = estimate_time_offset(cfg, trk, src, fps, T_sensor_from_camera, T_world_from_cam)
    m = match_frames(trk, src, mode=cfg.match, frame_rate_hz=fps, time_offset_s=offset, max_gap_s=cfg.max_gap_s)
    _check_overlap(cfg, trk, m, names, src, fps)
    try:
        T_trk_cam, fit = _fit_matched(cfg, m, T_sensor_from_camera, T_world_from_cam)
    except ValueError as exc:
        raise InputError(f"tracker file {trk.path}: {exc}") from exc
    fields, prior, prior_path = _fit_outputs(cfg, fit, names, src, m, T_trk_cam, T_ct_from_tracker, out_dir)
    trusted, problems, s = fields["trusted"], fields["problems"], fields["scale_mm_per_unit"]
    summary = {
        "poses_file": str(trk.path),
        "hand_eye_file": str(hand_eye) if hand_eye else None,
        "ct_from_tracker_file": str(ct_from_tracker) if ct_from_tracker else None,
        "input_units": units,
        "match": "index" if trk.key_kind == "frame" else "timestamp",
        "frame_rate_hz": fps if trk.key_kind == "time" else None,
        "time_offset_s": offset if trk.key_kind == "time" else None,
        "time_offset_search": offset_search,
        "samples": int(len(trk.keys)),
        "keyframes_registered": len(names),
        "keyframes_matched": int(len(m.indices)),
        "unmatched": {names[i]: why for i, why in m.unmatched.items()},
        **fields,
        "units": "mm; cloud = SfM frame",
    }
    if prior is not None:
        summary["prior"] = prior
    # each further SfM fragment has its own frame and scale: its own fit, on its own keyframes
    fragment_priors: dict[int, Path] = {}
    frags = []
    for fid, fdir in fragment_dirs(sfm_dir):
        entry, fprior = _fit_fragment(cfg, trk, fid, fdir, frames_dir, fps, offset, T_sensor_from_camera, T_ct_from_tracker,
                                      out_dir / "fragments" / str(fid))
        frags.append(entry)
        if fprior is not None:
            fragment_priors[fid] = fprior
    if frags:
        summary["fragments"] = frags
    summary_path = write_json(out_dir / "tracker.json", summary)
    if trusted:
        log.info("tracker: %d of %d keyframes matched, scale %.5g mm/unit (+-%.2f %%), residual %.3f mm RMS, %.2f deg",
                 len(m.indices), len(names), s, 100 * fit.scale_std_rel, fit.rms_mm, fit.median_rotation_deg)
    else:
        log.warning("tracker NOT trusted (%s); its scale and prior are not used", "; ".join(problems))
    return TrackerResult(summary_path, trusted, s, fit.rms_mm, prior_path, fragment_priors)
