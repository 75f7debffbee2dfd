import numpy as np
import pytest

from pipeline.register import solvers as sv
from pipeline.register.icp import IcpOptions, run_icp

from .conftest import make_problem, max_error_mm


@pytest.mark.parametrize("metric", ["point_to_plane", "point_to_point"])
def test_fine_icp_from_nearby_start(tube_scene, metric):
    """From a few degrees / millimetres / percent off, the robust ICP lands on the truth."""
    p = make_problem(tube_scene.tube, 11, n_points=8000)
    perturb = sv.make_similarity(1.04, sv.rodrigues(np.radians([3.0, -2.0, 2.0])), [1.5, -1.0, 0.5])
    T0 = perturb @ p.T_true
    opts = IcpOptions(iterations=200 if metric == "point_to_point" else 60, metric=metric, weighting="sigma")
    seen = []
    out = run_icp(p.cloud, tube_scene.target, T0, opts, callback=seen.append)
    assert out.converged and out.reason == "converged"
    assert max_error_mm(out.T, p) < 0.1
    assert 0.75 < out.inlier_fraction < 0.85  # 20 % outliers
    assert out.rms_mm < 0.2
    assert len(out.history) == out.iterations == len(seen)
    keys = {"iteration", "scale", "rms_mm", "inlier_fraction", "delta_rotation_deg", "delta_translation_mm"}
    assert keys <= set(out.history[0])
    assert out.history[-1]["delta_rotation_deg"] < opts.rotation_tol_deg


def test_rigid_icp_keeps_scale(tube_scene):
    p = make_problem(tube_scene.tube, 12, n_points=5000)
    T0 = sv.make_similarity(1.0, np.eye(3), [0.5, 0, 0]) @ p.T_true
    out = run_icp(p.cloud, tube_scene.target, T0, IcpOptions(iterations=30, metric="point_to_plane", weighting="sigma", with_scale=False))
    s0 = np.cbrt(np.linalg.det(T0[:3, :3]))
    assert abs(np.cbrt(np.linalg.det(out.T[:3, :3])) / s0 - 1) < 1e-9


def test_hints_do_not_change_result(tube_scene):
    p = make_problem(tube_scene.tube, 13, n_points=3000)
    T0 = sv.make_similarity(1.02, sv.rodrigues(np.radians([1.0, 0, 0])), [0.3, 0, 0]) @ p.T_true
    opts = IcpOptions(iterations=8, metric="point_to_plane", weighting="sigma")
    cold = run_icp(p.cloud, tube_scene.target, T0, opts)
    x0 = sv.apply(T0, p.cloud[:500])
    r1 = tube_scene.tree.closest_points(x0)
    r2 = tube_scene.tree.closest_points(x0, hint_faces=np.zeros(500, np.int64))
    np.testing.assert_array_equal(r1.distances, r2.distances)
    warm = run_icp(p.cloud, tube_scene.target, T0, opts, hints=np.zeros(len(p.cloud), np.int64))
    # the tree answers the same points with or without hints; only ties on shared edges may
    # pick a neighbouring face (another normal), which moves the result negligibly
    moved = np.linalg.norm(sv.apply(warm.T, p.cloud) - sv.apply(cold.T, p.cloud), axis=1)
    assert moved.max() < 0.01  # mm (measured: ~2 um after 8 iterations)
