"""Accuracy against a phantom's ground truth (the ``evaluate`` stage of a run on phantom data).

Measured, all in CT millimetres:
- ``camera_centre_rms_mm``: SfM camera centres mapped by the estimated ``T_ct_from_cloud`` versus
  the true centres (end to end: SfM + registration);
- ``camera_centre_rms_best_similarity_mm``: the same after the best similarity fit of the SfM
  centres to the true ones (SfM alone, independent of the registration);
- ``median_abs_distance_to_truth_mm`` / ``p90_abs_distance_to_truth_mm``: aligned dense cloud to
  the true surface ``ct_mesh.ply`` of the phantom; ``completeness``: share of the true surface that
  the cameras saw lying within 0.5 mm of the aligned cloud (as in ``pipeline.dense.evaluate``);
- ``registration_vs_best_similarity``: rotation (deg), scale ratio and centre offset between the
  estimated ``T_ct_from_cloud`` and the similarity fitted from the camera centres.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import apply, decompose_similarity, rotation_angle_deg, umeyama
from pipeline.io_utils import read_json, write_json
from pipeline.log import get_logger

log = get_logger(__name__)


def _gt_index(name: str, frames_info: dict) -> int | None:
    """Index of the ground-truth frame a keyframe came from."""
    for entry in frames_info.get("frames", frames_info.get("selected", [])):
        if isinstance(entry, dict) and entry.get("name") in (name, Path(name).stem):
            for key in ("source_index", "index", "frame_index"):
                if key in entry:
                    return int(entry[key])
    stem = Path(name).stem
    digits = "".join(ch for ch in stem if ch.isdigit())
    return int(digits) if digits else None


def camera_frames(run_dir: Path, gt) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(SfM ``R_world_from_camera`` (N, 3, 3), SfM centres (N, 3), true ``R_ct_from_camera``, true
    centres, names) of the registered keyframes that have ground truth."""
    cams = read_json(run_dir / "sfm" / "cameras.json")
    frames_info = read_json(run_dir / "frames" / "frames.json")
    gt_names = [Path(n).stem for n in gt.names]
    R_est, est, R_true, true, names = [], [], [], [], []
    for im in cams["images"]:
        stem = Path(im["name"]).stem
        idx = gt_names.index(stem) if stem in gt_names else _gt_index(im["name"], frames_info)
        if idx is None or not 0 <= idx < len(gt.names):
            continue
        R_est.append(np.asarray(im["cam_from_world"], float)[:3, :3].T)
        est.append(im["center"])
        R_true.append(gt.T_ct_from_camera[idx][:3, :3])
        true.append(gt.T_ct_from_camera[idx][:3, 3])
        names.append(im["name"])
    if len(est) < 3:
        raise InputError(f"fewer than 3 keyframes of {run_dir} could be matched to the ground truth frames")
    return np.asarray(R_est), np.asarray(est, float), np.asarray(R_true), np.asarray(true, float), names


def camera_centres(run_dir: Path, gt) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(SfM centres, true centres, names) of the registered keyframes that have ground truth."""
    _, est, _, true, names = camera_frames(run_dir, gt)
    return est, true, names


def median_true_depth_mm(gt) -> float:
    """Median true depth (mm) over every valid pixel of the phantom: the scene length of
    :func:`frame_alignment`."""
    return float(np.median(gt.depth_mm[gt.valid & (gt.depth_mm > 0)]))


def frame_alignment(R_est: np.ndarray, C_est: np.ndarray, R_true: np.ndarray, C_true: np.ndarray,
                    length_mm: float, iterations: int = 4) -> np.ndarray:
    """The similarity (4x4, SfM -> truth) that best maps the SfM cameras onto the true ones,
    orientations included.

    Each camera adds its centre and the three points ``length_mm`` (true units) ahead of it along
    its axes, and :func:`~pipeline.geometry.umeyama` fits all of them; the SfM points are placed
    ``length_mm / s`` ahead, with ``s`` the fit's scale, iterated from the centre-only fit. The
    centres alone leave the roll about a nearly straight camera path undetermined, so their fit
    turns with the noise of the centres and misplaces a cloud seen from that path; with the
    axes at the scene's depth the fit weighs a camera's orientation as much as the points it sees.
    """
    T = umeyama(C_est, C_true)
    axes = np.eye(3)
    for _ in range(max(1, iterations)):
        s = float(np.cbrt(np.linalg.det(T[:3, :3])))
        src = np.concatenate([C_est] + [C_est + (length_mm / s) * (R_est @ a) for a in axes])
        dst = np.concatenate([C_true] + [C_true + length_mm * (R_true @ a) for a in axes])
        T = umeyama(src, dst)
    return T


def run(*, run_dir: Path, ground_truth: Path, out_dir: Path) -> dict:
    """Measure the run in ``run_dir`` against the phantom in ``ground_truth``; writes ``evaluate.json``."""
    from pipeline._o3d import o3d
    from pipeline.dense.evaluate import cloud_accuracy
    from pipeline.phantom import load_ground_truth

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    gt = load_ground_truth(ground_truth)
    est, true, names = camera_centres(run_dir, gt)
    T_best = umeyama(est, true)
    rms_best = float(np.sqrt(np.mean(np.sum((apply(T_best, est) - true) ** 2, axis=1))))
    out: dict = {
        "frames_compared": len(names),
        "frames_in_ground_truth": len(gt.names),
        "camera_centre_rms_best_similarity_mm": rms_best,
        "frame": "CT (phantom) millimetres",
    }
    reg_file = run_dir / "register" / "registration.json"
    if reg_file.exists():
        reg = read_json(reg_file)
        T = np.asarray(reg["T_ct_from_cloud"], float).reshape(4, 4)
        err = np.linalg.norm(apply(T, est) - true, axis=1)
        out["camera_centre_rms_mm"] = float(np.sqrt(np.mean(err**2)))
        out["camera_centre_max_mm"] = float(err.max())
        s_e, R_e, _ = decompose_similarity(T)
        s_b, R_b, _ = decompose_similarity(T_best)
        out["registration_vs_best_similarity"] = {
            "rotation_deg": rotation_angle_deg(R_e.T @ R_b),
            "scale_ratio": s_e / s_b,
            "centroid_offset_mm": float(np.linalg.norm(apply(T, est.mean(0)[None])[0] - apply(T_best, est.mean(0)[None])[0])),
        }
        cloud = o3d.io.read_point_cloud(str(run_dir / "dense" / "cloud.ply"))
        acc = cloud_accuracy(apply(T, np.asarray(cloud.points)), gt)
        out["median_abs_distance_to_truth_mm"] = acc["median_distance_mm"]
        out["p90_abs_distance_to_truth_mm"] = acc["p90_distance_mm"]
        out["mean_abs_distance_to_truth_mm"] = acc["mean_distance_mm"]
        out["completeness"] = acc["completeness"]
        out["completeness_within_mm"] = acc["completeness_within_mm"]
        out["cloud_points"] = acc["num_points"]
    log.info("ground truth: camera centres %.3f mm (SfM alone %.3f mm)", out.get("camera_centre_rms_mm", float("nan")), rms_best)
    write_json(out_dir / "evaluate.json", out)
    return out
