"""Accuracy of the frames/sfm/dense stages against a phantom's ground truth (mm).

Used by ``scripts/bench_dense.py`` and the phantom tests. The SfM frame is mapped to the CT
frame by the similarity that best maps the SfM camera centres onto the true ones (Umeyama), so
the figures measure reconstruction alone, not registration.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import apply, umeyama
from pipeline.io_utils import read_json


def centre_alignment(sfm_dir: Path, gt) -> tuple[np.ndarray, float, int]:
    """(T_ct_from_sfm 4x4 similarity, camera-centre RMS after it in mm, matched cameras)."""
    cams = read_json(Path(sfm_dir) / "cameras.json")
    gt_names = {Path(n).stem: i for i, n in enumerate(gt.names)}
    est, true = [], []
    for im in cams["images"]:
        i = gt_names.get(Path(im["name"]).stem)
        if i is not None:
            est.append(im["center"])
            true.append(gt.T_ct_from_camera[i][:3, 3])
    if len(est) < 3:
        raise InputError(f"fewer than 3 cameras of {sfm_dir} match ground-truth frame names")
    est, true = np.asarray(est, float), np.asarray(true, float)
    T = umeyama(est, true, with_scale=True)
    rms = float(np.sqrt(np.mean(np.sum((apply(T, est) - true) ** 2, 1))))
    return T, rms, len(est)


def seen_surface_points(gt, voxel_mm: float = 0.2, frames: list[int] | None = None) -> np.ndarray:
    """True surface points seen by the phantom camera (back-projected depth), voxel-thinned."""
    from pipeline._o3d import o3d

    import cv2

    intr = gt.intrinsics
    K = intr.K
    pts = []
    idx = range(len(gt.names)) if frames is None else frames
    for i in idx:
        d = gt.depth_mm[i]
        ok = gt.valid[i] & (d > 0)
        v, u = np.nonzero(ok)
        uv = np.stack([u, v], 1).astype(np.float64).reshape(-1, 1, 2)  # OpenCV pixel centres
        if intr.model == "OPENCV_FISHEYE" and intr.is_distorted:
            xn = cv2.fisheye.undistortPoints(uv, K, np.array(intr.dist[:4])).reshape(-1, 2)
        elif intr.is_distorted:
            xn = cv2.undistortPoints(uv, K, np.array(intr.dist)).reshape(-1, 2)
        else:
            xn = (uv.reshape(-1, 2) - K[:2, 2]) / [K[0, 0], K[1, 1]]
        X = np.column_stack([xn, np.ones(len(xn))]) * d[v, u][:, None]  # z-depth along the axis
        pts.append(apply(gt.T_ct_from_camera[i], X))
    P = np.concatenate(pts)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    return np.asarray(pcd.voxel_down_sample(voxel_mm).points)


def cloud_accuracy(cloud_xyz_ct: np.ndarray, gt, *, within_mm: float = 0.5, seen: np.ndarray | None = None) -> dict:
    """Accuracy (cloud -> true mesh) and completeness (seen true surface -> cloud), mm."""
    from scipy.spatial import cKDTree

    from pipeline._o3d import o3d

    mesh = o3d.io.read_triangle_mesh(str(gt.ct_mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    d = scene.compute_distance(o3d.core.Tensor(cloud_xyz_ct.astype(np.float32))).numpy()
    if seen is None:
        seen = seen_surface_points(gt)
    dc, _ = cKDTree(cloud_xyz_ct).query(seen, distance_upper_bound=within_mm * 4)
    return {
        "num_points": int(len(cloud_xyz_ct)),
        "median_distance_mm": float(np.median(d)),
        "p90_distance_mm": float(np.percentile(d, 90)),
        "mean_distance_mm": float(np.mean(d)),
        "completeness": float(np.mean(dc <= within_mm)),
        "completeness_within_mm": within_mm,
        "num_seen_surface_points": int(len(seen)),
    }


def phantom_accuracy(phantom_dir: Path, sfm_dir: Path, dense_dir: Path | None = None) -> dict:
    """All figures of a run against ``phantom_dir``'s ground truth."""
    from pipeline._o3d import o3d
    from pipeline.phantom import load_ground_truth

    gt = load_ground_truth(phantom_dir)
    T, rms, n = centre_alignment(sfm_dir, gt)
    cams = read_json(Path(sfm_dir) / "cameras.json")
    out = {
        "registered": cams["registered"],
        "total": cams["total"],
        "registered_fraction": cams["registered"] / max(1, cams["total"]),
        "camera_centre_rms_mm": rms,
        "sfm_scale_mm_per_unit": float(np.cbrt(np.linalg.det(T[:3, :3]))),
    }
    if dense_dir is not None:
        pcd = o3d.io.read_point_cloud(str(Path(dense_dir) / "cloud.ply"))
        xyz = apply(T, np.asarray(pcd.points))
        out.update(cloud_accuracy(xyz, gt))
    return out
