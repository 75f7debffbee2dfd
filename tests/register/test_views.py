"""Oracle tests of the search / refine / assess pieces on endoscope views (issue 14).

The views are ray-cast from a camera path inside the lumen with smooth deformation, noise and
outliers (``tests.fixtures.endoscope_views``), never the mesh itself cut to a crop.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.register import solvers as sv
from pipeline.register.api import register_points
from pipeline.register.assess import assess_pose, cloud_noise, compared_score, fit_score_at, fit_terms, rank_by_common_band
from pipeline.register.config import RegisterConfig
from pipeline.register.freespace import FreeSpace, cube_directions, cube_index
from pipeline.register.matching import Target
from pipeline.register.search import camera_search
from pipeline.register.stage import load_camera_centres, parse_tolerance
from tests.fixtures.endoscope_views import PD01_AIR_SIDE, ViewMaker, registration_errors_mm


def _fast_cfg() -> RegisterConfig:
    """A lighter search than the default (test time), same algorithm and lumen table (a table
    of other settings is built anew: a coarser one changes which starts exist)."""
    return RegisterConfig(threads=2, search_directions=80, search_rolls=12, search_keep=3000, search_climb=800)


@pytest.fixture(scope="module")
def airway():
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import AirwayConfig

    a = make_airway(AirwayConfig(bifurcation=True, target_triangles=60_000), 0)
    V, F = a.vertices_mm, a.faces
    target = Target.from_mesh(V, F)
    space = FreeSpace(V, F)
    return V, F, target, space, ViewMaker(V, F)


@pytest.fixture(scope="module")
def real_airway():
    """The real upper airway (PD01 pharynx + larynx + trachea, cm -> mm)."""
    from pipeline.spatial.meshes import load_upper_airway_mm
    from tests.conftest import shared_path

    shared_path("upper-airway-pd01")
    V, F = load_upper_airway_mm(shared_path())
    return V, F, Target.from_mesh(V, F), FreeSpace(V, F), ViewMaker(V, F, air_side=PD01_AIR_SIDE)


def _observable_view(maker, seed, min_eig: float = 0.01):
    rng = np.random.default_rng(seed)
    for _ in range(20):
        v = maker.make(rng)
        if v.observable and v.eig_ratio > min_eig:
            return v
    raise AssertionError("no observable view")


def test_cube_map_index_round_trip():
    d = cube_directions(8)
    assert np.array_equal(cube_index(d, 8), np.arange(len(d)))


def test_generator_makes_view_like_clouds(airway):
    V, F, target, space, maker = airway
    v = maker.make(np.random.default_rng(3))
    s = np.cbrt(np.linalg.det(v.T_cloud_from_ct[:3, :3]))
    assert 0.1 <= s <= 10
    # cameras 3 mm apart, in the air; surface points within 40 mm of some camera
    assert np.allclose(np.linalg.norm(np.diff(v.cameras_ct, axis=0), axis=1), 3.0)
    assert (space.enclosure(v.cameras_ct) >= 0.5).all()
    d = np.linalg.norm(v.true_points_ct[:, None] - v.cameras_ct[None], axis=2).min(axis=1)
    assert d.max() <= 40.0 + 1e-6
    assert 0.12 < 1 - v.inlier.mean() < 0.18  # 15 % outliers
    # the cloud is deformed and noisy: not the mesh itself
    dist = np.asarray(target.tree.closest_points(sv.apply(v.T_ct_from_cloud, v.points[v.inlier])).distances)
    assert 0.1 < np.sqrt(np.mean(dist ** 2)) < 0.4
    assert 0.05 < cloud_noise(v.points) / s < 0.2


def _capped_tube(flip: bool, hole: bool):
    """A closed cylinder (air inside, radius 6 mm, 60 mm long), optionally with a patch of its
    wall cut out (an open, incomplete CT surface) and its winding reversed."""
    import trimesh

    m = trimesh.creation.cylinder(radius=6.0, height=60.0, sections=96)
    m = m.subdivide().subdivide()
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    if hole:  # a 40 x 120 deg window of the wall
        c = V[F].mean(axis=1)
        ang = np.degrees(np.arctan2(c[:, 1], c[:, 0]))
        F = F[~((np.abs(c[:, 2]) < 20) & (np.abs(ang) < 60) & (np.hypot(c[:, 0], c[:, 1]) > 5.9))]
    return V, (F[:, ::-1] if flip else F)


def test_lumen_test_matches_a_winding_number_oracle_and_ignores_the_normal_convention():
    import trimesh

    rng = np.random.default_rng(0)
    P = rng.uniform([-9, -9, -35], [9, 9, 35], size=(3000, 3))
    V, F = _capped_tube(False, False)
    truth = trimesh.Trimesh(V, F).contains(P)  # brute force: winding number of the closed tube
    near_wall = np.abs(np.hypot(P[:, 0], P[:, 1]) - 6.0) < 0.3
    for flip in (False, True):
        got = FreeSpace(*_capped_tube(flip, False)).in_lumen(P)
        assert np.mean(got[~near_wall] == truth[~near_wall]) > 0.995


def test_lumen_test_holds_on_an_open_surface_with_a_missing_patch():
    # beside a missing window of the wall, rays from a camera in the air escape through the gap
    # (counting walls in every direction puts it at the edge: 7 of 14 at [3, 0, 0]); the walls
    # it does see face it with their air side, those seen from the tissue around the tube with
    # their tissue side
    inside = np.array([[3.0, 0.0, 0.0], [5.5, 0.0, 0.0], [2.0, 1.0, 10.0], [0.0, 0.0, 0.0]])
    outside = np.array([[-8.0, 0.0, 0.0], [0.0, 8.0, 10.0], [0.0, 0.0, 33.0], [-7.0, -3.0, -25.0]])
    for flip in (False, True):
        space = FreeSpace(*_capped_tube(flip, True))
        assert space.oriented
        assert space.in_lumen(inside).all()
        assert not space.in_lumen(outside).any()


def test_search_finds_the_planted_pose(real_airway):
    V, F, target, space, maker = real_airway
    found = []
    for seed in (2, 3, 7):
        v = _observable_view(maker, seed)
        res = camera_search(v.points, v.cameras_cloud, target, space, RegisterConfig(), threads=2)
        errs = [registration_errors_mm(h.T_ct_from_cloud, v)[0] for h in res.hypotheses]
        found.append(min(errs))
    # a random pose of these views is 30-100 mm off; the search's best start must lie within
    # the refinement's basin (about 10 mm on a view 20-40 mm across) for most of them, and one
    # start lands within 1 mm (the benchmark measures the rates: benchmarks/register.md)
    assert sum(e < 12.0 for e in found) >= 2 and min(found) < 1.0, found


def test_registration_with_cameras_succeeds_within_half_a_millimetre(real_airway):
    V, F, target, space, maker = real_airway
    # well observable (a view near the 0.005 limit may rightly be flagged: the deformation
    # allowance can move it by more than the 0.5 mm a success claims)
    v = _observable_view(maker, 2, min_eig=0.03)
    reg = register_points(v.points, target.tree, V, F, _fast_cfg(), target=target, cameras=v.cameras_cloud, space=space)
    err, err_cam = registration_errors_mm(reg.T_ct_from_cloud, v)
    assert reg.success, reg.failure_reason
    assert err <= 0.5 and err_cam <= 0.5, (err, err_cam)
    assert {"search", "refine", "fine", "assess", "total"} <= set(reg.timings)


def test_prior_restricted_search(real_airway):
    V, F, target, space, maker = real_airway
    v = _observable_view(maker, 4, min_eig=0.03)  # well observable, as above
    rng = np.random.default_rng(0)
    T = v.T_ct_from_cloud
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    dR = sv.rodrigues(ax * np.deg2rad(20))
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    c = sv.apply(T, v.cameras_cloud.mean(axis=0)[None])[0]
    T_prior = sv.make_similarity(1.5 * s, dR @ (T[:3, :3] / s), np.zeros(3))
    T_prior[:3, 3] = c + rng.normal(size=3) * 5 - T_prior[:3, :3] @ v.cameras_cloud.mean(axis=0)
    reg = register_points(v.points, target.tree, V, F, _fast_cfg(), target=target, cameras=v.cameras_cloud,
                          space=space, T_init=T_prior)
    assert reg.search == "cameras+prior"
    err, _ = registration_errors_mm(reg.T_ct_from_cloud, v)
    assert reg.success and err <= 0.5, (err, reg.failure_reason)


def test_free_space_rejects_a_mirrored_pose(airway):
    V, F, target, space, maker = airway
    v = _observable_view(maker, 5, min_eig=0.03)  # well observable: the truth must pass
    cfg = RegisterConfig()
    T = v.T_ct_from_cloud
    ok = assess_pose(v.points, T, target, cfg, space=space, cameras=v.cameras_cloud)
    assert ok.success, ok.failure_reason
    # turn the cloud over about a tangent of the wall at its centroid: the surface lands near
    # itself, the cameras behind the wall
    x = sv.apply(T, v.points[v.inlier])
    c = x.mean(axis=0)
    n = np.asarray(target.face_normals[np.asarray(target.tree.closest_points(c[None]).faces)[0]])
    t = np.cross(n, [1.0, 0, 0])
    t /= np.linalg.norm(t)
    flip = np.eye(4)
    flip[:3, :3] = sv.rodrigues(t * np.pi)
    flip[:3, 3] = c - flip[:3, :3] @ c
    bad = assess_pose(v.points, flip @ T, target, cfg, space=space, cameras=v.cameras_cloud)
    assert not bad.success and "free space" in bad.failure_reason and bad.confidence == 0.0


def test_verdict_fails_a_pose_two_millimetres_off(airway):
    V, F, target, space, maker = airway
    v = _observable_view(maker, 6)
    cfg = RegisterConfig()
    T = v.T_ct_from_cloud.copy()
    rng = np.random.default_rng(1)
    for _ in range(3):
        u = rng.normal(size=3)
        T_off = T.copy()
        T_off[:3, 3] += 2.0 * u / np.linalg.norm(u)
        a = assess_pose(v.points, T_off, target, cfg, space=space, cameras=v.cameras_cloud)
        assert not a.success, "a pose 2 mm off passed"


def _tilted(T, v, axis, deg):
    c = sv.apply(T, v.points).mean(axis=0)
    D = np.eye(4)
    D[:3, :3] = sv.rodrigues(np.asarray(axis, float) * np.deg2rad(deg))
    D[:3, 3] = c - D[:3, :3] @ c
    return D @ T


def test_verdict_fails_a_tilted_pose(airway):
    """Poses tilted 3 deg about the view's centroid (> 0.5 mm off) keep residuals that look
    right; the verdict still fails every one (a refinement moves them back)."""
    V, F, target, space, maker = airway
    v = _observable_view(maker, 6, min_eig=0.03)
    cfg = RegisterConfig()
    assert assess_pose(v.points, v.T_ct_from_cloud, target, cfg, space=space, cameras=v.cameras_cloud).success
    for axis in np.eye(3):
        T = _tilted(v.T_ct_from_cloud, v, axis, 3.0)
        if registration_errors_mm(T, v)[0] <= 0.5:
            continue
        a = assess_pose(v.points, T, target, cfg, space=space, cameras=v.cameras_cloud)
        assert not a.success, (axis, a)


def test_verdict_median_check_fails_residuals_spread_up_to_the_threshold(airway):
    """The residual checks alone (the minimum and predicted-error checks off): a pose tilted
    3 deg (0.67 mm off) keeps its inlier RMS under 1.5 x the expected, as the RMS of residuals
    cut at the threshold does; their median gives it away."""
    V, F, target, space, maker = airway
    v = _observable_view(maker, 6)
    cfg = RegisterConfig(assess_stationary_mm=0.0, assess_max_predicted_error_mm=10.0)
    T = _tilted(v.T_ct_from_cloud, v, [1.0, 0.0, 0.0], 3.0)
    assert registration_errors_mm(T, v)[0] > 0.5
    a = assess_pose(v.points, T, target, cfg, space=space, cameras=v.cameras_cloud)
    assert a.rms_mm <= cfg.assess_max_rms_ratio * a.expected_rms_mm  # the RMS test alone passes it
    assert not a.success and "inlier median" in a.failure_reason
    assert assess_pose(v.points, v.T_ct_from_cloud, target, cfg, space=space, cameras=v.cameras_cloud).success


def _plane_target(half_mm: float = 40.0, n: int = 41) -> Target:
    g = np.linspace(-half_mm, half_mm, n)
    X, Y = np.meshgrid(g, g, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    i = np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]
    i = i.ravel()
    F = np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)])
    return Target.from_mesh(V, F)


def test_fit_scores_of_different_scales_compare_on_one_band():
    """A noisy planar patch with outliers on a plane: scale is unobservable there, yet on each
    pose's own threshold (its deformation allowance fixed in mm) the cloud shrunk to a quarter fits
    better, as a shrunken cloud fits a wrong wall better than the true pose fits the right one.
    On the true pose's band in cloud units the two tie; shrunk to 2 % it fails the size check."""
    rng = np.random.default_rng(0)
    target = _plane_target()
    xy = rng.uniform(-10, 10, size=(3000, 2))
    z = rng.normal(scale=0.1, size=3000)
    out = rng.random(3000) < 0.15
    z[out] += rng.choice([-1, 1], out.sum()) * rng.uniform(0.6, 3.0, out.sum())
    P = np.column_stack([xy, z])
    cfg = RegisterConfig()
    noise = cloud_noise(P)

    def shrunk(f):
        T = np.diag([f, f, f, 1.0])
        return fit_terms(P, T, target, cfg, noise, observability=False)

    f_true, f_small, f_tiny = shrunk(1.0), shrunk(0.25), shrunk(0.02)
    assert f_small["fit_score"] > f_true["fit_score"] + 0.05  # the bias of one's own band
    assert abs(compared_score(f_small, f_true) - f_true["fit_score"]) < 1e-9
    assert abs(compared_score(f_true, f_true) - f_true["fit_score"]) < 1e-12
    assert f_tiny["fit_score"] == 0.0 and f_tiny["size_ratio"] < cfg.assess_min_size_ratio
    a = assess_pose(P, np.diag([0.02, 0.02, 0.02, 1.0]), target, cfg)
    assert not a.success and "a cloud this small fits any wall" in a.failure_reason


def _band_fit(dist_mm: np.ndarray, scale: float, threshold_mm: float) -> dict:
    f = dict(dist=dist_mm, threshold_mm=threshold_mm, scale=scale, visible_fraction=1.0, lumen_factor=1.0, big_enough=True)
    f["fit_score"] = fit_score_at(f, threshold_mm)
    return f


def test_ranking_picks_the_pose_that_wins_on_both_bands_whatever_the_order():
    """Two poses that are each best on their own band (the nasal patches' view 24 of the
    benchmark): the true one (scale 6.7, 13 % outliers beyond its 0.95 mm band) and a cloud
    shrunk to a fifth that fits a wrong wall on its loose band with the outliers inside it.
    The shrunk pose has the higher own score, yet on the true pose's band (0.21 mm at its
    scale) it fits badly; the true pose fits nearly as well on the shrunk one's band. The
    true pose ranks first in every input order, its near-copies next."""
    rng = np.random.default_rng(0)
    n = 4000
    inl = rng.random(n) < 0.87
    d_true = np.where(inl, np.abs(rng.normal(scale=0.17, size=n)), rng.uniform(2.0, 10.0, n))
    d_small = np.abs(rng.normal(scale=0.28, size=n))
    f_true = _band_fit(d_true, 6.7, 0.95)
    f_copy = _band_fit(d_true * 1.01, 6.69, 0.95)
    f_small = _band_fit(d_small, 1.5, 0.90)
    f_bad = _band_fit(np.abs(rng.normal(scale=0.6, size=n)), 3.0, 0.92)
    assert f_small["fit_score"] > f_true["fit_score"]  # the old fixed point started from it and stayed
    assert compared_score(f_true, f_small) < f_small["fit_score"]  # ... since it is best on its own band
    fits = [f_small, f_bad, f_true, f_copy]
    names = ["small", "bad", "true", "copy"]
    for perm in ([0, 1, 2, 3], [2, 0, 3, 1], [3, 2, 1, 0], [1, 3, 0, 2]):
        order = rank_by_common_band([fits[k] for k in perm])
        ranked = [names[perm[k]] for k in order]
        assert ranked[:2] == ["true", "copy"], ranked
    # a single pose best on its own band is ranked first as before
    assert rank_by_common_band([f_bad, f_true])[0] == 1
    # no pose with a positive score: the order of the own scores (all 0, input order kept)
    zero = [_band_fit(np.full(10, 5.0), 1.0, 0.9) for _ in range(3)]
    assert list(rank_by_common_band(zero)) == [0, 1, 2]


def test_a_camera_beyond_a_missing_patch_scales_the_fit_only_when_allowed():
    V, F = _capped_tube(False, True)
    target, space = Target.from_mesh(V, F), FreeSpace(V, F)
    c = V[F].mean(axis=1)
    P = c[(c[:, 0] < -5.0) & (np.abs(c[:, 2]) < 15)]  # the wall opposite the window
    inside = np.array([[0.0, 0.0, -4.0], [0.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    beyond = np.array([[10.0, 0.0, 0.0]])  # out through the window: no wall crossed, none around it
    assert space.in_lumen(inside).all() and not space.in_lumen(beyond).any()
    assert not space.blocked(inside[-1], beyond, 0.0).any()
    cams = np.vstack([inside, beyond])
    T, noise = np.eye(4), 0.05
    strict = RegisterConfig(lumen_min_camera_fraction=1.0)
    f3 = fit_terms(P, T, target, strict, noise, space=space, cameras=inside)
    f4 = fit_terms(P, T, target, strict, noise, space=space, cameras=cams)
    assert f3["cameras_in_lumen"] and f3["fit_score"] > 0.5
    assert not f4["cameras_in_lumen"] and f4["fit_score"] == 0.0
    for frac, factor in ((0.75, 0.75), (0.8, 0.0)):
        cfg = RegisterConfig(lumen_min_camera_fraction=frac)
        f = fit_terms(P, T, target, cfg, noise, space=space, cameras=cams)
        assert f["lumen_factor"] == factor and not f["cameras_in_lumen"]
        assert f["fit_score"] == pytest.approx(factor * f3["fit_score"] * f["visible_fraction"] / f3["visible_fraction"])
        # the verdict still wants every camera in the lumen
        a = assess_pose(P, T, target, cfg, space=space, cameras=cams, noise_cloud=noise)
        assert not a.success and "a camera lies outside the CT lumen" in a.failure_reason


def test_table_score_kernel_matches_its_numpy_oracle_bit_for_bit():
    from pipeline.spatial import _core
    from pipeline.register.search import table_scores_numpy

    rng = np.random.default_rng(0)
    for M in (1, 2, 7, 8, 12, 13, 48):
        log_depth = np.log(rng.uniform(0.5, 30, size=(300, 864))).astype(np.float32)
        jj = rng.choice(300, 120)
        cells = rng.integers(0, 864, size=(500, M))
        log_len = np.log(rng.uniform(0.5, 30, M))
        w = np.exp(log_len) / np.median(np.exp(log_len))
        for tol in (0.1, 0.5):
            ref = table_scores_numpy(log_depth, jj, cells, log_len, w, tol, (-1.0, 1.0))
            got = _core.ray_table_scores(log_depth, jj, cells, log_len, w, tol, -1.0, 1.0, 2)
            assert np.array_equal(ref, got), (M, tol)
    with pytest.raises(ValueError):
        _core.ray_table_scores(log_depth, np.array([300]), cells, log_len, w, 0.1, -1.0, 1.0, 1)


def test_table_top_kernel_matches_its_numpy_oracle_ties_and_order_included():
    from pipeline.spatial import _core
    from pipeline.register.search import table_scores_numpy, table_top_numpy

    rng = np.random.default_rng(1)
    # few distinct depths: many equal scores, so the tie-break (lower flat index) decides
    log_depth = np.log(rng.integers(1, 4, size=(200, 864)).astype(np.float64)).astype(np.float32)
    cells = rng.integers(0, 864, size=(300, 12))
    log_len = np.log(rng.uniform(0.8, 3, 12))
    w = np.exp(log_len) / np.median(np.exp(log_len))
    for jj in (rng.choice(200, 150), np.arange(3), np.arange(0)):
        ref_scores = table_scores_numpy(log_depth, jj, cells, log_len, w, 0.2, (-0.5, 0.5))
        for keep in (0, 1, 17, 5000, 10 ** 6):
            ref_i, ref_s = table_top_numpy(ref_scores, keep)
            for threads in (1, 2):
                got_i, got_s = _core.ray_table_top(log_depth, jj, cells, log_len, w, 0.2, -0.5, 0.5, keep, threads)
                assert np.array_equal(ref_i, got_i) and np.array_equal(ref_s, got_s), (len(jj), keep, threads)
        assert np.all(np.isfinite(ref_s)) and len(ref_i) <= np.isfinite(ref_scores).sum()
        if len(jj) > 100:  # ties were tested
            fin = ref_scores[np.isfinite(ref_scores)]
            assert 0 < len(np.unique(fin)) < 0.2 * len(fin)


def test_search_keeps_the_same_hypotheses_with_the_kernel(airway):
    from pipeline.register import search as se

    V, F, target, space, maker = airway
    v = maker.make(np.random.default_rng(5))
    cfg = RegisterConfig(threads=2)
    table = space.lumen_table(target.tree, n=cfg.search_cube_cells, max_positions=cfg.search_positions)
    rays = se._Rays.from_cloud(v.points, v.cameras_cloud)
    sup = np.flatnonzero(se.supported(rays.P))
    prior = se.Prior(v.T_ct_from_cloud)
    for pr in (None, prior):
        R, pos, log_s = se._search_space(table, rays, cfg, pr, np.random.default_rng(0))
        pos = pos[:: max(1, len(pos) // 1500)]  # the oracle holds every score in memory
        a = se._score_table(table, rays, sup, R, pos, log_s, cfg, kernel=True)
        b = se._score_table(table, rays, sup, R, pos, log_s, cfg, kernel=False)
        assert len(a) > 0 and np.array_equal(a, b)


def test_barrier_walk_visits_every_step_once_coarse_first():
    from pipeline.register.assess import coarse_first

    for n in range(0, 130):
        steps = coarse_first(n)
        assert sorted(steps.tolist()) == list(range(1, n))
    assert coarse_first(9)[:3].tolist() == [8, 4, 2]


def test_second_search_recovers_a_pose_the_first_missed(airway):
    """A first search too coarse to find the pose (4 directions x 2 rolls, only climbed
    hypotheses verified) fails on the fit; the second, finer one (on by default) finds it and
    the verdict passes."""
    V, F, target, space, maker = airway
    v = _observable_view(maker, 2, min_eig=0.03)
    # 6 climbing rounds: with 8 the refinement of this first search's starts (all >= 20 mm off)
    # happens to land on the pose, and the second search would not be needed
    cfg = RegisterConfig(threads=2, search_positions=800, search_directions=4, search_rolls=2, search_keep=200,
                         search_climb=100, search_climb_rounds=6, search_verify_table=0, search_retry_directions=60,
                         search_retry_rolls=10, search_retry_keep=2000)
    first = camera_search(v.points, v.cameras_cloud, target, space, cfg, threads=2)
    assert min(registration_errors_mm(h.T_ct_from_cloud, v)[0] for h in first.hypotheses) > 5.0
    reg = register_points(v.points, target.tree, V, F, cfg, target=target, cameras=v.cameras_cloud, space=space)
    err, err_cam = registration_errors_mm(reg.T_ct_from_cloud, v)
    assert "retry_search" in reg.timings
    assert reg.success and err <= 0.5 and err_cam <= 0.5, (err, err_cam, reg.failure_reason)


def test_prior_retry_refines_the_starts_ranked_below_a_wrong_best(airway, monkeypatch):
    """The prior's search ranks a wrong pose first (planted in place of its last start: the truth
    shrunk to 0.4x, which fails the fit); refined alone it ends flagged and far off. With
    ``prior_retry_starts`` the search keeps further starts, and because that verdict fails on the
    fit (not on observability alone) they are refined too: the truth's basin among them wins."""
    import pipeline.register.api as api
    from pipeline.register.search import Hypothesis, Prior, SearchResult

    V, F, target, space, maker = airway
    v = _observable_view(maker, 2, min_eig=0.03)
    T = v.T_ct_from_cloud
    c = sv.apply(T, v.cameras_cloud.mean(axis=0)[None])[0]
    shrink = np.diag([0.4, 0.4, 0.4, 1.0])
    shrink[:3, 3] = 0.6 * c
    T_wrong = shrink @ T  # 0.4x about the true camera centroid
    real_search = api.camera_search

    def wrong_first(*args, **kw):  # as many starts as the settings ask for, the wrong one first
        res = real_search(*args, **kw)
        return SearchResult([Hypothesis(T_wrong, 1.0)] + res.hypotheses[:-1], res.evaluated, res.timings)

    monkeypatch.setattr(api, "camera_search", wrong_first)
    prior = Prior(T, 15.0, 30.0, 2.0)
    regs = {}
    for retry in (0, 3):
        cfg = RegisterConfig(threads=2, prior_starts=1, prior_retry_starts=retry)
        regs[retry] = register_points(v.points, target.tree, V, F, cfg, target=target, cameras=v.cameras_cloud,
                                      space=space, prior=prior)
    no_retry, retry = regs[0], regs[3]
    assert registration_errors_mm(no_retry.T_ct_from_cloud, v)[0] > 5.0 and not no_retry.success
    assert "retry_refine" not in no_retry.timings
    err, err_cam = registration_errors_mm(retry.T_ct_from_cloud, v)
    assert "retry_refine" in retry.timings
    assert retry.success and err <= 0.5 and err_cam <= 0.5, (err, err_cam, retry.failure_reason)


def test_unobservable_view_is_flagged():
    from pipeline.spatial.meshes import bent_tube

    # a straight, uniform tube: a view down it can slide along the axis and roll about it
    V, F = bent_tube(40_000, radius_mm=8.0, length_mm=120.0, bend_deg=0.0, wobble=0.0)
    target, space = Target.from_mesh(V, F), FreeSpace(V, F)
    maker = ViewMaker(V, F)
    v = maker.make(np.random.default_rng(0))
    assert not v.observable
    reg = register_points(v.points, target.tree, V, F, _fast_cfg(), target=target, cameras=v.cameras_cloud, space=space)
    assert not reg.success and "unobservable" in reg.failure_reason


def test_tolerance_and_camera_files(tmp_path):
    assert parse_tolerance("15mm,30deg,2x") == (15.0, 30.0, 2.0)
    assert parse_tolerance("2x, 5deg, 3mm") == (3.0, 5.0, 2.0)
    with pytest.raises(InputError, match="15mm,30deg,2x"):
        parse_tolerance("15,30,2")
    p = tmp_path / "c.txt"
    p.write_text("# x y z\n0 0 0\n1, 2, 3\n", encoding="utf-8")
    assert load_camera_centres(p).shape == (2, 3)
    p.write_text("0 0\n", encoding="utf-8")
    with pytest.raises(InputError, match="N x 3"):
        load_camera_centres(p)


def test_register_stage_rejects_a_mesh_in_metres(tmp_path, airway):
    from pipeline.ct.mesh_io import save_mesh_ply
    from pipeline.register.stage import run

    V, F, *_ = airway
    mesh = tmp_path / "ct_m.ply"
    save_mesh_ply(mesh, V / 1000.0, F)
    cloud = tmp_path / "c.npy"
    np.save(cloud, V[:100])
    with pytest.raises(InputError, match="looks like metres; pass --units m"):
        run(RegisterConfig(), cloud=cloud, ct_mesh=mesh, out_dir=tmp_path / "o")


def test_search_rays_avoid_the_rim_of_an_open_patch():
    """Rays towards the rim of a view slip past the end of an open CT patch at the true pose;
    the rays the search casts are drawn from points off the rim, and all of them meet it."""
    from pipeline.register import search as se

    g = np.linspace(-10.0, 10.0, 41)
    X, Y = np.meshgrid(g, g, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    n = len(g)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    F = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    space = FreeSpace(V, F)
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-10, 10, (6000, 2)), np.zeros(6000)])
    P += rng.normal(scale=0.1, size=P.shape)  # noise carries rim points past the patch's end
    camera = np.array([0.0, 0.0, 6.0])
    inner = se.interior(P, 0.45)
    r = np.linalg.norm(P[:, :2], axis=1, ord=np.inf)
    # the edge band goes, the inside stays (the centroid of random neighbours wanders a little)
    assert inner[r < 8.0].mean() > 0.95 and inner[r > 9.9].mean() < 0.01
    assert np.all(se.interior(P[:100], 0.45)) and np.all(se.interior(P, 0.0))  # too few to judge; off

    def misses(points):
        d = points - camera
        d = d[se._spread_subset(d / np.linalg.norm(d, axis=1, keepdims=True), 48)]
        return int(np.sum(~np.isfinite(space.cast(np.repeat(camera[None], len(d), 0),
                                                  d / np.linalg.norm(d, axis=1, keepdims=True)))))

    assert misses(P) >= 5  # farthest-point sampling of directions picks the rim
    assert misses(P[inner]) == 0


def test_best_per_position_matches_a_loop_oracle():
    from pipeline.register.search import best_per_position

    rng = np.random.default_rng(5)
    for n_keys, n_pos, cap in ((0, 5, 3), (1, 1, 1), (50, 7, 100), (500, 60, 20), (500, 600, 1000)):
        keys = rng.integers(0, n_pos, n_keys)
        seen, want = set(), []
        for i, k in enumerate(keys):  # ranked best first: the first time a position appears wins
            if k not in seen:
                seen.add(k)
                want.append(i)
        assert best_per_position(keys, cap).tolist() == want[:cap]


def test_second_search_verifies_table_hypotheses_it_would_not_climb():
    """The nasal patches' view 80 of the benchmark (``scripts/bench_register.py`` seed 10): the
    cameras' centroid sits 1.1 mm from a wall of a narrow slit. The table's hypotheses nearest the
    truth (1.5-2 mm, 9 deg off) lose the exact rays to wrong poses that agree by chance, so the
    climbing never starts from them; sent straight to the batched ICP
    (``search_retry_verify_table``) one lands in the truth's basin, and the registration succeeds.
    The view is rebuilt from the generator's state at that view (the benchmark draws a prior
    between views)."""
    from dataclasses import replace

    from pipeline.spatial.meshes import load_upper_airway_mm
    from tests.conftest import shared_path

    shared_path("upper-airway-pd01")
    V, F = load_upper_airway_mm(shared_path(), ("vest", "olf", "resp2"))
    target, space = Target.from_mesh(V, F), FreeSpace(V, F)
    rng = np.random.default_rng()
    rng.bit_generator.state = {"bit_generator": "PCG64", "has_uint32": 0, "uinteger": 3434578926,
                               "state": {"state": 35722162887461228070872666891819054439,
                                         "inc": 155168332176707774904512248224851075529}}
    v = ViewMaker(V, F, air_side=PD01_AIR_SIDE).make(rng, deform_mm=0.3)
    assert v.observable
    cfg = RegisterConfig(threads=2)
    retry = cfg.retry_search()
    errors = {}
    for n in (0, cfg.search_retry_verify_table):
        res = camera_search(v.points, v.cameras_cloud, target, space, replace(retry, search_verify_table=n),
                            threads=2, seed=cfg.seed + 1)
        errors[n] = [registration_errors_mm(h.T_ct_from_cloud, v)[0] for h in res.hypotheses]
    assert min(errors[0]) > 20.0, errors[0]
    # ranked first by the verified fit, a few mm off (the full refinement finishes it)
    assert errors[cfg.search_retry_verify_table][0] < 10.0, errors
    reg = register_points(v.points, target.tree, V, F, cfg, target=target, cameras=v.cameras_cloud, space=space)
    err, err_cam = registration_errors_mm(reg.T_ct_from_cloud, v)
    assert reg.success and err <= 0.5 and err_cam <= 0.5, (err, err_cam, reg.failure_reason)
