"""Figures of a pipeline run on a phantom, each independent of the registration's own residual.

* ``registered``: keyframes in the SfM model / keyframes;
* ``centre_rms_sfm_mm``: SfM camera centres after their best similarity fit to the true centres
  (SfM alone); ``centre_rms_e2e_mm``: mapped by the estimated ``T_ct_from_cloud`` (end to end
  through the registration, whose CT target is the mesh the ct stage extracted from the phantom's
  CT *volume*, not the phantom's mesh);
* ``dense_sfm``/``dense_e2e``: the dense cloud mapped by either transform against the TRUE
  surface (the phantom's ``ct_mesh.ply``): median and 90th percentile distance, completeness
  (share of the seen true surface within 0.5 mm of the cloud) and the number of points;
* ``dense_sfm_frames``, ``centre_rms_sfm_frames_mm``: the same with the similarity fitted to the
  cameras' centres *and* orientations (:func:`pipeline.evaluate.frame_alignment`, axes at the
  median true depth); ``rotation_sfm_deg`` / ``rotation_sfm_frames_deg``: median angle between
  the SfM and the true camera orientations after either fit. On a nearly straight path with
  noisy centres the centre-only fit turns about the path (realistic phantoms: 4-42 deg), which
  misplaces the cloud; the frame fit is the fairer "SfM alone" figure there, and still
  independent of the cloud.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import apply, umeyama
from pipeline.io_utils import read_json


def run_accuracy(run_dir: str | Path, phantom_dir: str | Path) -> dict:
    """The figures above for the run folder ``run_dir`` made from the phantom ``phantom_dir``."""
    from pipeline._o3d import o3d
    from pipeline.dense.evaluate import cloud_accuracy, seen_surface_points
    from pipeline.evaluate import camera_frames, frame_alignment, median_true_depth_mm
    from pipeline.phantom import load_ground_truth

    run_dir, phantom_dir = Path(run_dir), Path(phantom_dir)
    gt = load_ground_truth(phantom_dir)
    out: dict = {"run": str(run_dir), "phantom": str(phantom_dir), "frames": len(gt.names)}
    cams_path = run_dir / "sfm" / "cameras.json"
    if not cams_path.is_file():
        out["registered"] = 0
        out["failure"] = "sfm produced no model"
        return out
    cams = read_json(cams_path)
    out["registered"] = int(cams.get("registered", len(cams["images"])))
    out["keyframes"] = int(cams.get("total", len(gt.names)))
    R_est, est, R_true, true, _ = camera_frames(run_dir, gt)
    T_best = umeyama(est, true)
    T_frames = frame_alignment(R_est, est, R_true, true, median_true_depth_mm(gt))
    out["centre_rms_sfm_mm"] = _centre_rms(T_best, est, true)
    out["centre_rms_sfm_frames_mm"] = _centre_rms(T_frames, est, true)
    out["rotation_sfm_deg"] = _rotation_error_deg(T_best, R_est, R_true)
    out["rotation_sfm_frames_deg"] = _rotation_error_deg(T_frames, R_est, R_true)
    seen = seen_surface_points(gt)
    cloud_file = run_dir / "dense" / "cloud.ply"
    cloud = np.asarray(o3d.io.read_point_cloud(str(cloud_file)).points) if cloud_file.is_file() else np.zeros((0, 3))

    def dense(T):
        if len(cloud) == 0:
            return None
        a = cloud_accuracy(apply(T, cloud), gt, seen=seen)
        return {k: a[k] for k in ("median_distance_mm", "p90_distance_mm", "completeness", "num_points")}

    out["dense_sfm"] = dense(T_best)
    out["dense_sfm_frames"] = dense(T_frames)
    reg_file = run_dir / "register" / "registration.json"
    if reg_file.is_file():
        reg = read_json(reg_file)
        T = np.asarray(reg["T_ct_from_cloud"], float).reshape(4, 4)
        out["registration_success"] = bool(reg.get("success", False))
        out["registration_reason"] = reg.get("failure_reason") or reg.get("reason")
        out["centre_rms_e2e_mm"] = _centre_rms(T, est, true)
        out["dense_e2e"] = dense(T)
    else:
        out["registration_success"] = False
        out["registration_reason"] = "no registration.json"
    if not (run_dir / "ct").is_dir():
        raise InputError(f"{run_dir} has no ct stage; run with --ct <phantom>/ct.nii.gz")
    return out


def _centre_rms(T: np.ndarray, est: np.ndarray, true: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((apply(T, est) - true) ** 2, 1))))


def _rotation_error_deg(T: np.ndarray, R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Median angle (deg) between the camera orientations mapped by the similarity ``T`` and the true ones."""
    from pipeline.geometry import decompose_similarity, rotation_angle_deg

    _, R, _ = decompose_similarity(T)
    return float(np.median([rotation_angle_deg((R @ a).T @ b) for a, b in zip(R_est, R_true, strict=True)]))
