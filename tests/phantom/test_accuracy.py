"""The phantom accuracy figures on a run folder whose errors are known by construction."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.geometry import apply


def _similarity(s, angle_deg, t):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = s * Rotation.from_rotvec(np.radians(angle_deg) * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])).as_matrix()
    T[:3, 3] = t
    return T


def test_figures_of_a_known_run(tiny_phantom, tmp_path):
    from pipeline._o3d import o3d
    from pipeline.dense.evaluate import seen_surface_points
    from pipeline.phantom import load_ground_truth
    from pipeline.phantom.accuracy import run_accuracy

    gt = load_ground_truth(tiny_phantom)
    run = tmp_path / "run"
    for d in ("sfm", "dense", "register", "ct", "frames"):
        (run / d).mkdir(parents=True)
    T_cloud_from_ct = _similarity(0.05, 40.0, [1.0, -2.0, 3.0])  # an arbitrary SfM frame
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.02, (len(gt.names), 3))  # 0.02 mm per axis on the true centres
    centres_sfm = apply(T_cloud_from_ct, gt.camera_centres_mm + noise)
    images = [{"name": n.removesuffix(".png"), "center": c.tolist()} for n, c in zip(gt.names, centres_sfm)]
    (run / "sfm" / "cameras.json").write_text(json.dumps({"images": images, "registered": len(images), "total": len(images)}))
    (run / "frames" / "frames.json").write_text(json.dumps({"frames": []}))
    seen = seen_surface_points(gt)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(apply(T_cloud_from_ct, seen)))
    o3d.io.write_point_cloud(str(run / "dense" / "cloud.ply"), pc)
    # the registration is 2 mm off along x
    T_est = np.linalg.inv(T_cloud_from_ct)
    T_est[0, 3] += 2.0
    (run / "register" / "registration.json").write_text(json.dumps({"T_ct_from_cloud": T_est.tolist(), "success": True}))
    out = run_accuracy(run, tiny_phantom)
    assert out["registered"] == len(gt.names)
    assert out["centre_rms_sfm_mm"] == pytest.approx(0.02 * np.sqrt(3), rel=0.7)
    assert out["centre_rms_e2e_mm"] == pytest.approx(np.sqrt(2.0**2 + 3 * 0.02**2), rel=0.1)
    assert out["dense_sfm"]["median_distance_mm"] < 0.05 and out["dense_sfm"]["completeness"] > 0.9
    assert out["dense_e2e"]["completeness"] < out["dense_sfm"]["completeness"]
