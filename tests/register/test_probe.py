"""Oracle tests of probing the weak directions (pipeline.register.probe) and of the deformation
the predicted error assumes, on ray-cast endoscope views (deformed, noisy, with outliers).

The ringed procedural airway (phantom seed 2) has a chain of minima along the lumen, one ring
(about 3.7 mm) apart: an ICP started 4 mm down the lumen settles one ring over with a fit as
good as the truth's (the 0.3 mm deformation allows it). Nothing may call that a success.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.register import solvers as sv
from pipeline.register.api import _probe, register_points
from pipeline.register.assess import assess_pose, cloud_noise, deformation_estimate_mm, fit_terms, on_the_flank
from pipeline.register.config import RegisterConfig
from pipeline.register.icp import fine_options, run_icp
from pipeline.register.matching import Target
from pipeline.register.probe import rms_displacement_mm, step_along, weak_directions
from tests.fixtures.endoscope_views import ViewMaker, registration_errors_mm


@pytest.fixture(scope="module")
def ringed():
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import PhantomConfig

    a = make_airway(PhantomConfig(seed=2).airway, 2)
    V, F = a.vertices_mm, a.faces
    target = Target.from_mesh(V, F)
    # a 27 mm stretch down the lumen (10 stops 3 mm apart)
    v = ViewMaker(V, F).make(np.random.default_rng(3), n_stops=10, max_points=8000)
    return V, F, target, v


def _slid(v, target, cfg, mm):
    """ICP from the truth displaced ``mm`` along the weakest direction of the fit."""
    P, T0 = v.points, v.T_ct_from_cloud
    f = fit_terms(P, T0, target, cfg, cloud_noise(P))
    inl = f["inliers"]
    E, c, r = weak_directions(sv.apply(T0, P[inl]), target.face_normals[f["faces"][inl]], 1)
    Ts = step_along(T0, E[:, 0], mm, c, r, P[:: max(1, len(P) // 256)])
    return run_icp(P, target, Ts, fine_options(cfg, Ts, 2)).T


def test_displacement_is_measured_in_millimetres():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 3)) * 10
    N = rng.normal(size=(500, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    E, c, r = weak_directions(X, N, 2)
    for j in range(2):
        for mm in (0.5, 3.0, 6.0):
            T = step_along(np.eye(4), E[:, j], mm, c, r, X)
            assert abs(rms_displacement_mm(T, np.eye(4), X) - mm) < 0.01 * mm


def test_probe_finds_the_minimum_one_ring_over(ringed):
    V, F, target, v = ringed
    cfg = RegisterConfig(threads=2)
    T_stuck = _slid(v, target, cfg, 4.0)
    assert registration_errors_mm(T_stuck, v)[0] > 2.0  # the refinement alone stays a ring over
    noise = cloud_noise(v.points)
    pr = _probe(v.points, T_stuck, target, cfg, noise, threads=2)
    errs = [registration_errors_mm(T, v)[0] for T in [pr.T_ct_from_cloud, *pr.alternatives]]
    assert min(errs) < 0.5, errs
    # with that alternative the verdict calls the stuck pose ambiguous
    a = assess_pose(v.points, pr.T_ct_from_cloud, target, cfg, alternatives=pr.alternatives, noise_cloud=noise, threads=2)
    if registration_errors_mm(pr.T_ct_from_cloud, v)[0] > 0.5:
        assert not a.success and "ambiguous" in a.failure_reason


def test_registration_of_the_ringed_view_is_no_false_success(ringed):
    V, F, target, v = ringed
    for kw in ({}, {"cameras": v.cameras_cloud}):
        # a lighter camera search than the default (test time), the same algorithm
        cfg = RegisterConfig(threads=2, search_positions=800, search_directions=80, search_rolls=12,
                             search_keep=3000, search_climb=800)
        reg = register_points(v.points, target.tree, V, F, cfg, target=target, **kw)
        err = registration_errors_mm(reg.T_ct_from_cloud, v)[0]
        assert not reg.success or err <= 0.5, (list(kw), err)


def test_a_minimum_one_ring_over_is_behind_a_barrier_a_slope_is_not(ringed):
    """The margin's distinct alternatives: the minimum one ring over (an ICP from 4 mm down the
    lumen) lies behind a barrier of the fit; a pose 1.5 mm up the slope of the truth's own
    minimum (no refinement) does not, and neither does the truth seen from there."""
    V, F, target, v = ringed
    cfg = RegisterConfig(threads=2)
    noise = cloud_noise(v.points)
    T_min = run_icp(v.points, target, v.T_ct_from_cloud, fine_options(cfg, v.T_ct_from_cloud, 2)).T
    T_ring = _slid(v, target, cfg, 4.0)
    assert rms_displacement_mm(T_ring, T_min, v.points) > 2.0
    assert not on_the_flank(v.points, T_min, T_ring, target, cfg, noise, threads=2)
    assert not on_the_flank(v.points, T_ring, T_min, target, cfg, noise, threads=2)
    f = fit_terms(v.points, T_min, target, cfg, noise)
    inl = f["inliers"]
    E, c, r = weak_directions(sv.apply(T_min, v.points[inl]), target.face_normals[f["faces"][inl]], 1)
    T_up = step_along(T_min, E[:, 0], 1.5, c, r, v.points[:: max(1, len(v.points) // 256)])
    assert fit_terms(v.points, T_up, target, cfg, noise)["fit_score"] < f["fit_score"]
    assert on_the_flank(v.points, T_min, T_up, target, cfg, noise, threads=2)
    assert on_the_flank(v.points, T_up, T_min, target, cfg, noise, threads=2)


def test_deformation_estimate_follows_the_residuals():
    """The bound on the deformation follows the smooth part of the residuals, never the truth
    from below, and says nothing where the pose absorbs the deformation."""
    cfg = RegisterConfig()
    rng = np.random.default_rng(1)
    n = 4000
    X = np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), np.zeros(n)])  # 60 mm across
    N = np.tile([0.0, 0.0, 1.0], (n, 1))
    hi, lo = cfg.assess_deformation_mm / 2, cfg.assess_deformation_min_mm
    noise = 0.1 * rng.standard_normal(n)

    def field(rms):  # a smooth field along the normals: plane waves of 15-25 mm wavelength
        f = sum(np.sin(X[:, :2] @ (2 * np.pi / rng.uniform(15, 25) * rng.normal(size=2) / 1.4) + rng.uniform(0, 6.3))
                for _ in range(4))
        f -= np.polyval(np.polyfit(X[:, 0], f, 1), X[:, 0])  # what a tilt of the pose would take out
        return f * rms / np.sqrt(np.mean(f ** 2))

    # residuals at the noise: the floor
    assert deformation_estimate_mm(X, N, noise, 0.1, cfg) == pytest.approx(lo)
    # far above the allowance: what the residuals show, not the allowance (a cloud distorted
    # beyond it must not be judged as if it were within it)
    far = deformation_estimate_mm(X, N, noise + field(1.0), 0.1, cfg)
    assert 0.8 <= far <= 1.2
    # in between: more smooth residual, more deformation, and the bound is above the field's RMS
    a, b = deformation_estimate_mm(X, N, noise + field(0.06), 0.1, cfg), deformation_estimate_mm(X, N, noise + field(0.1), 0.1, cfg)
    assert 0.06 <= a < b <= hi and b >= 0.1
    # the stated noise level does not matter (the discs measure the white part themselves), and
    # 2 % of points spread evenly within 1 mm of the surface (outliers near a wall) add nothing smooth
    for wrong in (0.05, 0.2):
        assert deformation_estimate_mm(X, N, noise, wrong, cfg) == pytest.approx(lo)
    near = noise.copy()
    pick = rng.choice(n, n // 50, replace=False)
    near[pick] = rng.uniform(-1, 1, len(pick))
    assert deformation_estimate_mm(X, N, near, 0.1, cfg) == pytest.approx(lo)
    # a view of 6 mm across, a fraction of one correlation patch: the pose absorbs a deformation,
    # the residual says nothing, and the bound is the allowance's
    assert deformation_estimate_mm(X / 10, N, noise, 0.1, cfg) == pytest.approx(hi)
