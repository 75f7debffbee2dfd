"""End-to-end registration on synthetic ground truth (a 10-trial version of the benchmark)."""

import numpy as np
import pytest

from pipeline.register import solvers as sv
from pipeline.register.api import landmark_transform, register_points
from pipeline.register.config import RegisterConfig
from pipeline.register.matching import Target
from pipeline.register.tree import build_tree

from .conftest import Problem, make_problem, max_error_mm


def _run(scene, p: Problem, **kw):
    return register_points(p.cloud, scene.tree, scene.tube.vertices, scene.tube.faces, RegisterConfig(), target=scene.target, **kw)


@pytest.mark.slow
def test_random_similarities_on_phantom(phantom_scene):
    """Partial camera-visible stretches, noise, 20 % outliers, any pose and scale 0.1..10."""
    results = []
    for trial in range(10):
        p = make_problem(phantom_scene.tube, 1000 + trial, n_points=5000)
        reg = _run(phantom_scene, p)
        err = max_error_mm(reg.T_ct_from_cloud, p)
        results.append((err, reg.success))
        if err > 0.25:
            assert not reg.success, f"trial {trial}: failed (max error {err:.2f} mm) without the failure flag"
    n_ok = sum(err <= 0.25 for err, _ in results)
    assert n_ok >= 9, results
    # the flag is not raised on good results either (mostly)
    assert sum(s for err, s in results if err <= 0.25) >= n_ok - 1


def test_random_similarities_on_real_airway(airway_scene):
    """The same kind of trials against the real (CT-derived) upper-airway mesh."""
    for trial in range(3):
        p = make_problem(airway_scene.tube, 2000 + trial, n_points=6000)
        reg = _run(airway_scene, p)
        err = max_error_mm(reg.T_ct_from_cloud, p)
        assert err <= 0.25 and reg.success, (trial, err, reg.failure_reason)


def test_result_fields_and_inverse(tube_scene):
    p = make_problem(tube_scene.tube, 7, n_points=10000)
    reg = _run(tube_scene, p)
    assert reg.success and reg.failure_reason == "" and 0 < reg.confidence <= 1
    assert max_error_mm(reg.T_ct_from_cloud, p) < 0.25
    s_true = np.cbrt(np.linalg.det(p.T_true[:3, :3]))
    assert abs(reg.scale / s_true - 1) < 2e-3
    assert reg.converged and reg.reason == "converged"
    assert 0.7 < reg.inlier_fraction < 0.9
    assert reg.rms_mm < 0.2
    assert {"init", "coarse", "refine", "fine", "total"} <= set(reg.timings)
    stages = {h["stage"] for h in reg.history}
    assert {"refine", "fine"} <= stages
    j = reg.to_json()
    assert np.asarray(j["T_ct_from_cloud"]).shape == (4, 4)
    # registering the aligned cloud again from the found transform's inverse problem: the CT
    # surface points mapped into the cloud frame come back
    back = sv.apply(sv.invert_similarity(reg.T_ct_from_cloud), p.truth_ct)
    assert np.max(np.linalg.norm(back - p.truth_cloud, axis=1)) < 0.25 / s_true * 1.01 + 1e-9


def test_given_initial_transform_and_landmarks(tube_scene):
    p = make_problem(tube_scene.tube, 8, n_points=8000)
    T0 = sv.make_similarity(1.03, sv.rodrigues(np.radians([2.0, 1.0, -2.0])), [1.0, 0.5, 0]) @ p.T_true
    reg = _run(tube_scene, p, T_init=T0)
    assert reg.candidates == 0 and reg.success
    assert max_error_mm(reg.T_ct_from_cloud, p) < 0.25
    # paired landmarks (noisy by 0.5 mm) as initialisation
    rng = np.random.default_rng(0)
    idx = rng.choice(len(p.truth_ct), 4, replace=False)
    T_lm = landmark_transform(p.truth_cloud[idx], p.truth_ct[idx] + rng.normal(scale=0.5, size=(4, 3)))
    assert max_error_mm(T_lm, p) < 10
    reg = _run(tube_scene, p, T_init=T_lm)
    assert reg.success and max_error_mm(reg.T_ct_from_cloud, p) < 0.25


def test_failures_of_a_crippled_search_are_flagged(tube_scene):
    """With 4 initial candidates some trials land in wrong basins: each of those is flagged."""
    cfg = RegisterConfig(positions=2, roll_samples=1, so3_samples=0, scale_factors=[1.0], refine_candidates=2)
    failures = 0
    for trial in range(8):
        p = make_problem(tube_scene.tube, 3000 + trial, n_points=5000)
        reg = register_points(p.cloud, tube_scene.tree, tube_scene.tube.vertices, tube_scene.tube.faces, cfg, target=tube_scene.target)
        if max_error_mm(reg.T_ct_from_cloud, p) > 0.25:
            failures += 1
            assert not reg.success and reg.failure_reason and reg.confidence == 0.0
    assert failures >= 1  # the crippled search does fail on these seeds (else this test proves nothing)


def test_failure_flag_on_featureless_cylinder():
    """A straight circular tube: sliding and rolling fit equally well -> ambiguous, flagged."""
    import trimesh

    cyl = trimesh.creation.cylinder(radius=8.0, height=120.0, sections=128)
    cyl = cyl.subdivide().subdivide()
    V, F = np.asarray(cyl.vertices), np.asarray(cyl.faces)
    keep = np.abs(V[F].mean(axis=1)[:, 2]) < 59.0  # drop the caps
    V, F = V, F[keep]
    tree = build_tree(V, F)
    rng = np.random.default_rng(5)
    # a stretch of the wall in the middle
    z = rng.uniform(-25, 25, 8000)
    th = rng.uniform(0, 2 * np.pi, 8000)
    pts = np.column_stack([8 * np.cos(th), 8 * np.sin(th), z]) + rng.normal(scale=0.05, size=(8000, 3))
    reg = register_points(pts * 0.5, tree, V, F, RegisterConfig(), target=Target.from_mesh(V, F, tree))
    assert not reg.success
    assert "ambiguous" in reg.failure_reason


def test_failure_flag_on_unrelated_cloud(tube_scene):
    """A blob of random points matches nothing: the result is flagged."""
    rng = np.random.default_rng(6)
    pts = rng.normal(size=(5000, 3)) * [5, 3, 2]
    reg = _run(tube_scene, Problem(pts, np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4)))
    assert not reg.success and reg.confidence == 0.0
    assert reg.failure_reason


def test_rejects_bad_input(tube_scene):
    with pytest.raises(ValueError):
        register_points(np.zeros((5, 3)), tube_scene.tree, tube_scene.tube.vertices, tube_scene.tube.faces)
    with pytest.raises(ValueError):
        register_points(np.zeros((50, 2)), tube_scene.tree, tube_scene.tube.vertices, tube_scene.tube.faces)
    with pytest.raises(ValueError):
        register_points(np.random.default_rng(0).normal(size=(50, 3)), tube_scene.tree, tube_scene.tube.vertices,
                        tube_scene.tube.faces, RegisterConfig(method="bogus"))
