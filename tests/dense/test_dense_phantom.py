"""End to end on a small phantom (20 frames, 320x256): SfM poses and the dense cloud vs truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.dense import DenseConfig
from pipeline.dense import run as dense
from pipeline.errors import StageFailed


def expected_backend() -> str:
    """The backend 'auto' picks with the installed pycolmap: COLMAP PatchMatch where it has CUDA."""
    import pycolmap

    return "colmap" if pycolmap.has_cuda else "torch"


@pytest.fixture(scope="module")
def dense_run(small_phantom_run):
    root = small_phantom_run
    res = dense(DenseConfig(), frames_dir=root / "frames", sfm_dir=root / "sfm", out_dir=root / "dense")
    return root, res


def test_sfm_registers_every_frame_on_the_true_path(small_phantom_run):
    from pipeline.dense.evaluate import phantom_accuracy

    acc = phantom_accuracy(small_phantom_run / "ph", small_phantom_run / "sfm")
    assert acc["registered_fraction"] >= 0.95
    assert acc["camera_centre_rms_mm"] <= 0.2


def test_dense_cloud_is_accurate_and_complete(dense_run):
    from pipeline._o3d import o3d
    from pipeline.dense.evaluate import centre_alignment, cloud_accuracy
    from pipeline.geometry import apply
    from pipeline.phantom import load_ground_truth

    root, res = dense_run
    gt = load_ground_truth(root / "ph")
    T, _, _ = centre_alignment(root / "sfm", gt)
    pcd = o3d.io.read_point_cloud(str(res.cloud_path))
    assert pcd.has_normals() and pcd.has_colors()
    xyz = apply(T, np.asarray(pcd.points))
    acc = cloud_accuracy(xyz, gt)
    assert acc["num_points"] >= 50_000
    assert acc["median_distance_mm"] <= 0.10
    assert acc["p90_distance_mm"] <= 0.4
    assert acc["completeness"] >= 0.5
    # normals agree with the true surface normals (the phantom's point into the lumen)
    mesh = o3d.io.read_triangle_mesh(str(gt.ct_mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    sub = np.arange(0, len(xyz), 10)
    closest = scene.compute_closest_points(o3d.core.Tensor(xyz[sub].astype(np.float32)))
    n_true = closest["primitive_normals"].numpy()
    n_est = np.asarray(pcd.normals)[sub] @ T[:3, :3].T
    n_est /= np.linalg.norm(n_est, axis=1, keepdims=True)
    cos = np.abs(np.sum(n_true * n_est, 1))
    assert np.median(cos) > np.cos(np.radians(20))
    assert np.mean(np.sum(n_true * n_est, 1) > 0) > 0.95  # and face the same way


def test_surface_and_summary(dense_run):
    from pipeline._o3d import o3d

    root, res = dense_run
    mesh = o3d.io.read_triangle_mesh(str(res.surface_path))
    assert len(mesh.vertices) > 1000 and len(mesh.triangles) > 1000
    info = json.loads(res.summary_path.read_text(encoding="utf-8"))
    assert info["backend"] == expected_backend()
    assert info["num_points"] == res.num_points <= info["num_fused_points"]
    assert info["num_views"] == 20 and info["units"].startswith("sfm")


def test_dense_fails_loudly_when_nothing_matches(small_phantom_run, tmp_path):
    root = small_phantom_run
    with pytest.raises(StageFailed, match="dense"):
        dense(DenseConfig(min_ncc=1.01, poisson_depth=0), frames_dir=root / "frames", sfm_dir=root / "sfm", out_dir=tmp_path)
    assert not (tmp_path / "cloud.ply").exists()
