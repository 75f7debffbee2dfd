"""Plane sweep, winner-take-all, box filter and fusion against analytic scenes."""

from __future__ import annotations

import numpy as np
import torch

from pipeline.dense.mvs import PlaneSweep, box, fuse, winner

CPU = torch.device("cpu")


def test_box_filter_matches_brute_force():
    rng = np.random.default_rng(0)
    x = rng.random((3, 17, 23)).astype(np.float32)
    got = box(torch.from_numpy(x), 5).numpy()
    pad = np.pad(x, ((0, 0), (2, 2), (2, 2)), mode="reflect")
    want = np.zeros_like(x)
    for dy in range(5):
        for dx in range(5):
            want += pad[:, dy : dy + 17, dx : dx + 23]
    np.testing.assert_allclose(got, want / 25, atol=1e-5)


def test_winner_parabola_finds_the_sub_hypothesis_peak():
    D = 9
    idx = torch.arange(D, dtype=torch.float32).view(D, 1, 1)
    peaks = torch.tensor([[3.3, 5.75], [0.0, 8.0]])
    score = -((idx - peaks) ** 2)
    frac, best, i = winner(score)
    assert abs(frac[0, 0] - 3.3) < 1e-3 and abs(frac[0, 1] - 5.75) < 1e-3
    assert frac[1, 0] == 0 and frac[1, 1] == 8  # at the ends: no extrapolation
    assert i.dtype == torch.int64 and best.shape == (2, 2)


def _sweep(model, r, sources, dmin, dmax, **kw):
    sw = PlaneSweep(model, CPU, window=5, num_best=2)
    with torch.inference_mode():
        return sw.depth(r, sources, dmin, dmax, kw.get("D", 32), kw.get("Dr", 8), 2.0, 0.5, 1.0)


def test_plane_sweep_recovers_a_fronto_parallel_plane(plane_scene):
    model, depths = plane_scene((0, 0, 0), (0.12, 0, 0), (-0.12, 0, 0), (0, 0.12, 0), (0, -0.1, 0.1))
    dm = _sweep(model, 0, [1, 2, 3, 4], 1.0, 4.0)
    d = dm.depth.numpy()
    ok = d > 0
    assert ok.mean() > 0.8
    rel = np.abs(d[ok] - depths[0][ok]) / depths[0][ok]
    coarse_step_rel = (1 / 1.0 - 1 / 4.0) / 31 * 2.0  # one coarse inverse-depth step, relative at depth 2
    assert np.median(rel) < 0.1 * coarse_step_rel  # refinement + parabola: far below one step
    assert np.percentile(rel, 95) < 0.5 * coarse_step_rel


def test_plane_sweep_on_a_slanted_plane_and_rotated_views(plane_scene):
    model, depths = plane_scene(
        (0, 0, 0, 0), (0.15, 0, 0, 4.0), (-0.15, 0, 0, -4.0), (0, 0.15, 0, 0), n=(0.25, 0.0, 1.0), c=2.0
    )
    dm = _sweep(model, 0, [1, 2, 3], 1.0, 5.0, D=48)
    d = dm.depth.numpy()
    ok = d > 0
    assert ok.mean() > 0.7
    rel = np.abs(d[ok] - depths[0][ok]) / depths[0][ok]
    assert np.median(rel) < 0.005


def test_depth_outside_the_range_is_rejected_not_clamped(plane_scene):
    model, _ = plane_scene((0, 0, 0), (0.12, 0, 0), (-0.12, 0, 0))
    dm = _sweep(model, 0, [1, 2], 3.0, 6.0)  # the plane at depth 2 lies outside
    assert (dm.depth > 0).float().mean() < 0.05


def test_fusion_keeps_consistent_points_on_the_surface_and_drops_the_rest(plane_scene):
    model, depths = plane_scene((0, 0, 0), (0.1, 0, 0), (-0.1, 0, 0), (0, 0.1, 0))
    dt = [torch.from_numpy(d.astype(np.float32)) for d in depths]
    dt[3] = dt[3] * 1.05  # one wrong depth map
    nb = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    fused = fuse(model, dt, nb, min_consistent=2, max_reproj_px=1.0, max_rel_depth=0.01, device=CPU)
    assert len(fused.xyz) > 0.6 * 3 * depths[0].size
    np.testing.assert_allclose(fused.xyz[:, 2], 2.0, atol=2e-3)  # all on the plane z = 2
    assert fused.num_views.min() >= 3
    # normals face the cameras (-z), colours carried over
    defined = np.linalg.norm(fused.normals, axis=1) > 0.5  # undefined only on the depth-map border
    assert defined.mean() > 0.9
    assert np.all(fused.normals[defined, 2] < -0.99)
    assert fused.rgb.dtype == np.uint8
    # demanding agreement of all three others rejects everything (view 3 disagrees)
    none = fuse(model, dt, nb, min_consistent=3, max_reproj_px=1.0, max_rel_depth=0.01, device=CPU)
    assert len(none.xyz) == 0


def test_config_errors_name_the_key(tmp_path):
    import pycolmap
    import pytest

    from pipeline.dense import DenseConfig, run
    from pipeline.dense.stage import resolve
    from pipeline.errors import ConfigError, InputError

    with pytest.raises(ConfigError, match="dense.preset"):
        resolve(DenseConfig(preset="ultra"))
    with pytest.raises(ConfigError, match="dense.backend"):
        resolve(DenseConfig(backend="magic"))
    assert resolve(DenseConfig(preset="fast")).max_image_size_px < DenseConfig().max_image_size_px
    with pytest.raises(InputError, match="sfm stage"):
        run(DenseConfig(), frames_dir=tmp_path, sfm_dir=tmp_path, out_dir=tmp_path / "d")
    if not pycolmap.has_cuda:
        (tmp_path / "model").mkdir()
        with pytest.raises(ConfigError, match="CUDA"):
            run(DenseConfig(backend="colmap"), frames_dir=tmp_path, sfm_dir=tmp_path, out_dir=tmp_path / "d")


def test_fast_preset_keeps_explicit_settings():
    from pipeline.dense import DenseConfig
    from pipeline.dense.stage import resolve

    fast = resolve(DenseConfig(preset="fast", num_hypotheses=48))
    assert fast.num_hypotheses == 48 and fast.max_image_size_px == 160


def test_median_filter_replaces_spikes_keeps_holes_and_empties_isolated_depths():
    from pipeline.dense.stage import median_filtered

    rng = np.random.default_rng(3)
    d = np.full((40, 50), 2.0, np.float32)
    spikes = rng.random(d.shape) < 0.05
    d[spikes] = 3.0
    d[10:20, 10:20] = 0  # a hole
    d[30:40, 30:50] = 0
    d[35, 40] = 2.0  # an isolated depth in an empty region
    out = median_filtered(torch.from_numpy(d), 5).numpy()
    assert np.all(out[d == 0] == 0)  # never invents depth
    inner = np.zeros_like(spikes)
    inner[2:-2, 2:-2] = True
    far = inner & (d > 0) & (np.abs(np.arange(40)[:, None] - 15) > 8) & (np.arange(40)[:, None] < 26)
    assert np.all(out[far] == 2.0)  # spikes away from holes are gone
    assert out[35, 40] == 0


def test_more_refinement_passes_recover_pixels_whose_coarse_answer_was_off(plane_scene):
    model, depths = plane_scene((0, 0, 0), (0.12, 0, 0), (-0.12, 0, 0), (0, 0.12, 0), n=(0.25, 0.0, 1.0))
    sw = PlaneSweep(model, CPU, window=5, num_best=2)
    with torch.inference_mode():
        # a narrow refinement range (+-0.5 coarse steps) misses wherever the coarse answer is a step off
        one = sw.depth(0, [1, 2, 3], 1.0, 5.0, 16, 4, 0.5, 0.5, 1.0, refine_passes=1).depth.numpy()
        three = sw.depth(0, [1, 2, 3], 1.0, 5.0, 16, 4, 0.5, 0.5, 1.0, refine_passes=3).depth.numpy()
    assert (three > 0).mean() > (one > 0).mean() + 0.05
    ok = three > 0
    rel = np.abs(three[ok] - depths[0][ok]) / depths[0][ok]
    assert np.median(rel) < 0.01


def _path_model(n_views: int, rng):
    """Views along a line looking at a wall, each seeing the sparse points within a window."""
    from pipeline.dense.views import SparseModel, View

    X = np.stack([rng.uniform(-2, n_views * 0.1 + 2, 4000), rng.uniform(-1, 1, 4000), np.full(4000, 5.0)], 1)
    views = []
    for i in range(n_views):
        c = np.array([i * 0.1, 0.0, 0.0])
        T = np.eye(4)
        T[:3, 3] = -c
        seen = np.flatnonzero(np.abs(X[:, 0] - c[0]) < 1.5 + rng.uniform(0, 0.5))
        seen = seen[rng.random(len(seen)) < 0.7]
        views.append(View(f"{i:04d}.png", np.eye(3), T, np.zeros((4, 4), np.float32), point_ids=(seen + 100).astype(np.int64)))
    return SparseModel(views, X, {i + 100: i for i in range(len(X))}, (4, 4))


def test_source_selection_equals_the_all_pairs_oracle_and_stays_linear_on_long_paths():
    from pipeline.dense.views import MAX_SOURCE_CANDIDATES, select_sources

    rng = np.random.default_rng(0)
    small = _path_model(MAX_SOURCE_CANDIDATES + 1, rng)
    for args in ((4, 1.0, 0), (6, 0.5, 2), (8, 3.0, 3)):
        assert select_sources(small, *args) == select_sources(small, *args, max_candidates=None), args
    long = _path_model(400, rng)
    fast = select_sources(long, 6, 0.5, 2)
    every = select_sources(long, 6, 0.5, 2, max_candidates=None)
    # on a long path the views sharing the most points are the neighbours: the same choice
    same = np.mean([set(a) == set(b) for a, b in zip(fast, every)])
    assert same >= 0.95, same
    assert all(len(a) == 6 for a in fast)


def test_highpass_removes_a_shading_ramp_and_keeps_the_texture():
    from pipeline.dense.mvs import highpass

    h, w = 60, 80
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    valid = np.hypot(xx - w / 2, yy - h / 2) < 28
    ramp = 40 + 1.5 * xx + 0.8 * yy  # the tip light's shading, locally linear
    tex = 6 * np.sin(xx * 1.3) * np.cos(yy * 1.1)  # fine texture (periods of ~5 px)
    inner = np.hypot(xx - w / 2, yy - h / 2) < 12  # far from the mask edge (3 sigma of the blur)
    out = highpass(ramp, valid, 4.0)
    assert np.abs(out[inner]).max() < 1e-3 and (out[~valid] == 0).all()
    kept = highpass(ramp + tex, valid, 4.0)
    assert np.corrcoef(kept[inner], tex[inner])[0, 1] > 0.99


def test_highpass_matching_ignores_shading_that_moves_with_the_camera(plane_scene):
    """A weak texture under the same bright spot in every view (the tip light): the depths are
    more exact on the high-passed images (measured median relative error 0.0074 -> 0.0035)."""
    model, depths = plane_scene((0, 0, 0), (0.12, 0, 0), (-0.12, 0, 0), (0, 0.12, 0), (0, -0.1, 0.1))
    h, w = depths[0].shape
    yy, xx = np.mgrid[:h, :w]
    shade = 60 * np.exp(-((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (2 * 25.0**2))
    for v in model.views:
        v._images = (((v.gray - 128) * 0.08 + 100 + shade).astype(np.float32), v.color, v.mask)

    def median_rel(hp):
        sw = PlaneSweep(model, CPU, window=7, num_best=2, highpass_px=hp)
        with torch.inference_mode():
            d = sw.depth(0, [1, 2, 3, 4], 1.0, 8.0, 32, 8, 2.0, 0.5, 1.0).depth.numpy()
        ok = d > 0
        assert ok.mean() > 0.9
        return float(np.median(np.abs(d[ok] - depths[0][ok]) / depths[0][ok]))

    assert median_rel(8.0) < 0.6 * median_rel(0.0)
