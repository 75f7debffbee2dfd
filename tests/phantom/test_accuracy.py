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
    R_cloud_from_ct = T_cloud_from_ct[:3, :3] / np.cbrt(np.linalg.det(T_cloud_from_ct[:3, :3]))
    images = []
    for n, c, T_ct_cam in zip(gt.names, centres_sfm, gt.T_ct_from_camera):
        M = np.eye(4)
        M[:3, :3] = (R_cloud_from_ct @ T_ct_cam[:3, :3]).T  # cam_from_world, exact orientations
        M[:3, 3] = -M[:3, :3] @ c
        images.append({"name": n.removesuffix(".png"), "center": c.tolist(), "cam_from_world": M.tolist()})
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
    # exact orientations: the frame fit keeps them exact, the centres stay as close
    assert out["rotation_sfm_frames_deg"] < 0.2
    assert out["centre_rms_sfm_frames_mm"] == pytest.approx(out["centre_rms_sfm_mm"], rel=0.2)
    assert out["dense_sfm_frames"]["median_distance_mm"] < 0.05 and out["dense_sfm_frames"]["completeness"] > 0.9
    assert out["dense_e2e"]["completeness"] < out["dense_sfm"]["completeness"]


def test_frame_alignment_fixes_the_roll_that_noisy_centres_on_a_straight_path_leave_open():
    """Cameras along a nearly straight line: their centres do not fix the roll about it, their axes do.

    The SfM frame is a known similarity of the truth with 0.2 mm noise on the centres and exact
    orientations; the centre-only fit turns about the path, the frame fit recovers the similarity.
    """
    from scipy.spatial.transform import Rotation

    from pipeline.evaluate import frame_alignment
    from pipeline.geometry import decompose_similarity, invert, rotation_angle_deg, umeyama

    rng = np.random.default_rng(3)
    n = 40
    z = np.linspace(0.0, 20.0, n)
    C_true = np.column_stack([0.3 * np.sin(z / 6.0), np.zeros(n), z])  # 20 mm, nearly straight
    R_true = Rotation.from_euler("xyz", rng.normal(0, 8, (n, 3)), degrees=True).as_matrix()
    T_sfm_from_true = _similarity(0.3, 70.0, [2.0, 1.0, -4.0])
    s, R, _ = decompose_similarity(T_sfm_from_true)
    C_est = apply(T_sfm_from_true, C_true + rng.normal(0, 0.2, (n, 3)))
    R_est = R @ R_true
    truth = invert(T_sfm_from_true)
    _, R_c, _ = decompose_similarity(umeyama(C_est, C_true))
    T_f = frame_alignment(R_est, C_est, R_true, C_true, length_mm=8.0)
    s_f, R_f, _ = decompose_similarity(T_f)
    _, R_truth, _ = decompose_similarity(truth)
    err_centres, err_frames = rotation_angle_deg(R_c.T @ R_truth), rotation_angle_deg(R_f.T @ R_truth)
    assert err_centres > 2.0  # the centres alone leave the roll open
    assert err_frames < 1.0 and err_frames < 0.25 * err_centres
    assert s_f == pytest.approx(1 / s, rel=0.02)
    assert np.sqrt(np.mean(np.sum((apply(T_f, C_est) - C_true) ** 2, 1))) < 1.2 * 0.2 * np.sqrt(3)  # the noise
