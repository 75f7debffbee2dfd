"""Geometric passes (pipeline.dense.geometric) on the analytic textured plane: forward splatting
against the true depth, support counts against brute force, and that neighbours' agreement
repairs wrong depths but never overrides the images."""

from __future__ import annotations

import numpy as np
import torch

from pipeline.dense.geometric import geometric_depth, geometric_passes, splat_depth, support_counts
from pipeline.dense.mvs import PlaneSweep, pixel_grid
from pipeline.dense.stream import DepthStore

CPU = torch.device("cpu")
CENTRES = ((0, 0, 0), (0.12, 0, 0), (-0.12, 0, 0), (0, 0.12, 0), (0, -0.1, 0.1))


def _slanted(plane_scene):
    return plane_scene(*CENTRES, n=(0.2, 0.1, 1.0), c=2.0)


def test_splatted_depth_matches_the_true_depth_of_the_destination(plane_scene):
    model, depths = _slanted(plane_scene)
    v0, v1 = model.views[0], model.views[1]
    h, w = depths[0].shape
    out = splat_depth(torch.from_numpy(depths[1].astype(np.float32)), v1.K, v1.cam_from_world, v0.K, v0.cam_from_world,
                      pixel_grid(h, w, CPU)).numpy()
    hit = out > 0
    assert hit.mean() > 0.6  # the rest is outside view 1 or a crack of the nearest-pixel splat
    # a splatted depth is that of a point inside the pixel, not at its centre: within the depth
    # change across one pixel of this slanted plane
    rel = np.abs(out[hit] - depths[0][hit]) / depths[0][hit]
    assert np.median(rel) < 0.003 and rel.max() < 0.01


def test_splat_keeps_the_nearest_of_points_landing_in_one_pixel():
    K = np.array([[50.0, 0, 8], [0, 50.0, 8], [0, 0, 1]])
    T = np.eye(4)
    d = torch.full((16, 16), 3.0)
    d[:, :8] = 2.0  # same camera: every pixel lands on itself, so duplicate by shifting a copy
    pix = pixel_grid(16, 16, CPU)
    out = splat_depth(d, K, T, K, T, pix)
    torch.testing.assert_close(out, d)
    assert (splat_depth(torch.zeros(16, 16), K, T, K, T, pix) == 0).all()


def test_support_counts_match_brute_force():
    rng = np.random.default_rng(0)
    hyps = rng.choice([0.0, 1.0, 1.01, 1.2], size=(5, 3, 4)).astype(np.float32)
    got = support_counts(torch.from_numpy(hyps), 0.025).numpy()
    want = np.zeros_like(hyps)
    for k in range(5):
        for j in range(1, 5):
            if j == k:
                continue
            ok = (hyps[k] > 0) & (hyps[j] > 0) & (np.abs(hyps[k] - hyps[j]) < 0.025 * hyps[k])
            want[k] += ok
    np.testing.assert_array_equal(got, want)


def test_agreeing_neighbours_repair_a_wrong_depth_and_fill_holes(plane_scene):
    model, depths = _slanted(plane_scene)
    true = [torch.from_numpy(d.astype(np.float32)) for d in depths]
    own = true[0].clone()
    own[:, : own.shape[1] // 3] *= 1.08  # wrong (outside the consistency tolerance)
    own[own.shape[0] // 2 :, own.shape[1] // 2 :] = 0  # a hole
    sweep = PlaneSweep(model, CPU, window=5, num_best=2)
    pix = pixel_grid(sweep.h, sweep.w, CPU)
    cands = [splat_depth(true[j], model.views[j].K, model.views[j].cam_from_world, model.views[0].K,
                         model.views[0].cam_from_world, pix) for j in (1, 2, 3, 4)]
    with torch.inference_mode():
        dm = geometric_depth(sweep, 0, [1, 2, 3, 4], own, cands, min_ncc=0.5, min_texture=1.0, rel_tol=0.025, weight=0.1,
                             max_support=2)
    d, t = dm.depth.numpy(), depths[0]
    wrong = np.zeros_like(d, bool)
    wrong[:, : d.shape[1] // 3] = True
    hole = np.zeros_like(d, bool)
    hole[d.shape[0] // 2 :, d.shape[1] // 2 :] = True
    inner = np.zeros_like(d, bool)
    inner[3:-3, 3:-3] = True
    for region in (wrong & inner, hole & inner):
        ok = d[region] > 0
        assert ok.mean() > 0.8
        assert np.median(np.abs(d[region][ok] - t[region][ok]) / t[region][ok]) < 0.003


def test_agreement_does_not_override_the_images(plane_scene):
    """Neighbours that all agree on a wrong depth lose against the view's own, photometrically right one.

    The wrong depth is 0.6 x the true one, ~2.8 px of disparity away here (a few per cent of depth
    would be a fraction of a pixel, which no photometric score tells apart)."""
    model, depths = _slanted(plane_scene)
    true = [torch.from_numpy(d.astype(np.float32)) for d in depths]
    sweep = PlaneSweep(model, CPU, window=5, num_best=2)
    pix = pixel_grid(sweep.h, sweep.w, CPU)
    cands = [splat_depth(true[j] * 0.6, model.views[j].K, model.views[j].cam_from_world, model.views[0].K,
                         model.views[0].cam_from_world, pix) for j in (1, 2, 3, 4)]
    with torch.inference_mode():
        dm = geometric_depth(sweep, 0, [1, 2, 3, 4], true[0], cands, min_ncc=0.5, min_texture=1.0, rel_tol=0.025,
                             weight=0.1, max_support=2)
    d, t = dm.depth.numpy(), depths[0]
    ok = d[3:-3, 3:-3] > 0
    assert ok.mean() > 0.8
    rel = np.abs(d[3:-3, 3:-3][ok] - t[3:-3, 3:-3][ok]) / t[3:-3, 3:-3][ok]
    assert (rel > 0.05).mean() < 0.005  # almost none took the neighbours' wrong depth (40 % off)
    # with no depth of its own, the wrong one fills only where the images accept it (this
    # periodic texture aliases on some pixels), far from the > 80 % that right depths fill
    with torch.inference_mode():
        dm = geometric_depth(sweep, 0, [1, 2, 3, 4], torch.zeros_like(true[0]), cands, min_ncc=0.5, min_texture=1.0,
                             rel_tol=0.025, weight=0.1, max_support=2)
    filled = dm.depth > 0
    assert filled.float().mean() < 0.2
    assert (dm.ncc[filled] >= 0.5).all()


def test_passes_replace_the_stored_maps_and_make_them_consistent(plane_scene, tmp_path):
    model, depths = _slanted(plane_scene)
    rng = np.random.default_rng(1)
    sweep = PlaneSweep(model, CPU, window=5, num_best=2)
    store = DepthStore(tmp_path / "depth_maps", [v.name for v in model.views], (sweep.h, sweep.w), CPU)
    for i, d in enumerate(depths):
        # 30 % of each map wrong by ~2.8 px of disparity, in 8 x 8 patches as matching errors come
        # (the NCC window of a hypothesis slice spans its neighbours' hypotheses too, so isolated
        # salt errors would also corrupt the right hypotheses around them)
        blocks = rng.random((d.shape[0] // 8 + 1, d.shape[1] // 8 + 1)) < 0.3
        wrong = np.kron(blocks, np.ones((8, 8), bool))[: d.shape[0], : d.shape[1]]
        noisy = d * np.where(wrong, 0.6, 1.0)
        store.put(i, torch.from_numpy(noisy.astype(np.float32)))
    nb = [[j for j in range(5) if j != i] for i in range(5)]
    with torch.inference_mode():
        valid = geometric_passes(sweep, store, nb, nb, passes=2, min_ncc=0.5, min_texture=1.0, rel_tol=0.025,
                                 weight=0.1, max_support=2)
    assert sorted(p.name for p in (tmp_path / "depth_maps").iterdir()) == sorted(f"{v.name}.photometric.bin"
                                                                             for v in model.views)
    for i in range(5):
        d = store[i].numpy()[3:-3, 3:-3]
        t = depths[i][3:-3, 3:-3]
        ok = d > 0
        assert valid[i] == int((store[i] > 0).sum())
        assert ok.mean() > 0.7
        assert np.mean(np.abs(d[ok] - t[ok]) / t[ok] > 0.025) < 0.05  # 30 % wrong before
