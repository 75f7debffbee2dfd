"""Figures of a pipeline run on a phantom, each independent of the registration's own residual.

* ``registered``: keyframes in the SfM model / keyframes;
* ``centre_rms_sfm_mm``: SfM camera centres after their best similarity fit to the true centres
  (SfM alone); ``centre_rms_e2e_mm``: mapped by the estimated ``T_ct_from_cloud`` (end to end
  through the registration, whose CT target is the mesh the ct stage extracted from the phantom's
  CT *volume*, not the phantom's mesh);
* ``dense_sfm``/``dense_e2e``: the dense cloud mapped by either transform against the TRUE
  surface (the phantom's ``ct_mesh.ply``): median and 90th percentile distance, completeness
  (share of the seen true surface within 0.5 mm of the cloud) and the number of points.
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
    from pipeline.evaluate import camera_centres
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
    est, true, _ = camera_centres(run_dir, gt)
    T_best = umeyama(est, true)
    out["centre_rms_sfm_mm"] = float(np.sqrt(np.mean(np.sum((apply(T_best, est) - true) ** 2, 1))))
    seen = seen_surface_points(gt)
    cloud_file = run_dir / "dense" / "cloud.ply"
    cloud = np.asarray(o3d.io.read_point_cloud(str(cloud_file)).points) if cloud_file.is_file() else np.zeros((0, 3))

    def dense(T):
        if len(cloud) == 0:
            return None
        a = cloud_accuracy(apply(T, cloud), gt, seen=seen)
        return {k: a[k] for k in ("median_distance_mm", "p90_distance_mm", "completeness", "num_points")}

    out["dense_sfm"] = dense(T_best)
    reg_file = run_dir / "register" / "registration.json"
    if reg_file.is_file():
        reg = read_json(reg_file)
        T = np.asarray(reg["T_ct_from_cloud"], float).reshape(4, 4)
        out["registration_success"] = bool(reg.get("success", False))
        out["registration_reason"] = reg.get("failure_reason") or reg.get("reason")
        out["centre_rms_e2e_mm"] = float(np.sqrt(np.mean(np.sum((apply(T, est) - true) ** 2, 1))))
        out["dense_e2e"] = dense(T)
    else:
        out["registration_success"] = False
        out["registration_reason"] = "no registration.json"
    if not (run_dir / "ct").is_dir():
        raise InputError(f"{run_dir} has no ct stage; run with --ct <phantom>/ct.nii.gz")
    return out
