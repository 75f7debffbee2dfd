"""Depth hypotheses from the neighbouring depth maps (multi-view propagation).

After the plane sweep every view has a photometric depth map. On low-texture tissue the NCC
curve of a pixel is flat over a wide range of depths: the winner-take-all answer of one view is
then one of many almost equally good depths, and neighbouring views pick different ones, so the
consistency check rejects them although each view's images would accept the common depth.

A geometric pass gives each view, per pixel, the depths its consistency neighbours found for
the same surface (their depth maps forward-projected into it with a z-buffer) beside its own
answer, scores every hypothesis photometrically in the view's own images (the same NCC over its
best sources as the sweep) and chooses by ``NCC + weight x min(support, max_support)``, where the
support of a hypothesis is the number of neighbours whose depth agrees with it within the
consistency check's depth tolerance; a short NCC-only sweep around the chosen depth then puts it
back at the view's own sub-pixel optimum (a splatted depth belongs to a point somewhere inside the
pixel, not at its centre). A hypothesis must still pass ``min_ncc`` and the texture
filter in the view's own images, and the fusion's consistency check is applied afterwards as
before: the pass changes which depth a pixel takes, not what is accepted. Pixels with no depth of
their own get one only where a neighbour's depth is photometrically acceptable here (hole filling
supported by other views). Passes are Jacobi iterations: every view of pass ``k`` reads the maps
of pass ``k - 1``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.dense.mvs import DepthMap, PlaneSweep, pixel_grid, winner


def splat_depth(depth: torch.Tensor, K_src: np.ndarray, T_src: np.ndarray, K_dst: np.ndarray, T_dst: np.ndarray,
                pix: torch.Tensor) -> torch.Tensor:
    """Depth map of a source view seen from a destination view, (H, W), 0 where nothing lands.

    Each valid source pixel is back-projected, moved into the destination camera and written to
    the destination pixel it falls in; where several land in one pixel the nearest wins (z-buffer).

    Args:
        depth: (H, W) source depths (0 = none), SfM units; both views at the same working size.
        K_src, K_dst: 3x3 intrinsics (COLMAP convention); T_src, T_dst: 4x4 ``cam_from_world``.
        pix: (3, H*W) homogeneous pixel centres (:func:`~pipeline.dense.mvs.pixel_grid`).
    """
    h, w = depth.shape
    dev = depth.device
    d = depth.reshape(-1)
    sel = torch.nonzero(d > 0).squeeze(1)
    out = torch.full((h * w,), float("inf"), device=dev)
    if sel.numel() == 0:
        return torch.zeros(h, w, device=dev)
    T = T_dst @ np.linalg.inv(T_src)  # dst_from_src
    M = torch.from_numpy((K_dst @ T[:3, :3] @ np.linalg.inv(K_src)).astype(np.float32)).to(dev)
    b = torch.from_numpy((K_dst @ T[:3, 3]).astype(np.float32)).to(dev)
    x = (M @ pix[:, sel]) * d[sel] + b[:, None]  # (3, M) destination pixels x depth
    z = x[2]
    zc = z.clamp_min(1e-9)
    u = torch.floor(x[0] / zc)
    v = torch.floor(x[1] / zc)
    ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = (v[ok] * w + u[ok]).long()
    out.scatter_reduce_(0, idx, z[ok], reduce="amin")
    return torch.where(torch.isfinite(out), out, torch.zeros_like(out)).view(h, w)


def support_counts(hyps: torch.Tensor, rel_tol: float) -> torch.Tensor:
    """Per hypothesis and pixel: neighbour maps (rows 1..) whose depth agrees within ``rel_tol``.

    Args:
        hyps: (D, H, W) depths, row 0 the view's own, rows 1.. one per neighbour; 0 = none.

    Returns:
        (D, H, W) float counts; a neighbour does not count for its own row.
    """
    D = hyps.shape[0]
    cnt = torch.zeros_like(hyps)
    valid = hyps > 0
    for j in range(1, D):  # voters: the neighbours' maps
        vj = valid[j]
        agree = ((hyps - hyps[j]).abs() < rel_tol * hyps) & vj & valid
        agree[j] = False
        cnt += agree
    return cnt


def geometric_depth(sweep: PlaneSweep, r: int, sources: list[int], own: torch.Tensor, cands: list[torch.Tensor], *,
                    min_ncc: float, min_texture: float, rel_tol: float, weight: float, max_support: int,
                    refine_hypotheses: int = 5, refine_rel: float = 0.0125) -> DepthMap:
    """One view's depth chosen among its own and its neighbours' depths (see the module docstring).

    Args:
        own: (H, W) the view's depth (0 = none); cands: (H, W) neighbours' depths splatted into it.
        rel_tol: relative depth difference within which a neighbour supports a hypothesis.
        weight, max_support: the NCC bonus per supporting neighbour and the most counted.
        refine_hypotheses, refine_rel: the short NCC-only sweep around the chosen depth, this many
            inverse depths within +-``refine_rel`` of it (relative), parabola through the best.

    Returns:
        The chosen depth (0 where no hypothesis passes ``min_ncc`` and the texture filter) and its NCC.
    """
    hyps = torch.stack([own] + list(cands))  # (D, H, W)
    valid = hyps > 0
    support = support_counts(hyps, rel_tol).clamp_(max=float(max_support))
    # placeholders for missing hypotheses (their own score is discarded) still enter the NCC
    # windows of their neighbours in the same slice: fill them with the pixel's own depth, else its
    # first candidate, so that a slice stays as smooth as the surface and a window near a hole
    # is not warped by a far-off depth
    fill = hyps[valid].median() if bool(valid.any()) else torch.tensor(1.0, device=hyps.device)
    ref = torch.full_like(own, float(fill))
    for k in range(hyps.shape[0] - 1, -1, -1):  # row 0 (own) written last: it wins
        ref = torch.where(valid[k], hyps[k], ref)
    # first the nearest depth of the same slice within one pixel (the cracks of the splat), so a
    # slice keeps one surface; then the reference
    inf = torch.full_like(hyps, float("inf"))
    near = -F.max_pool2d(-torch.where(valid, hyps, inf)[:, None], 3, stride=1, padding=1)[:, 0]
    place = torch.where(torch.isfinite(near), near, ref[None])
    invd = 1.0 / torch.where(valid, hyps, place).clamp_min(1e-12)
    ncc = sweep.fine.aggregate(r, sources, invd, sweep.num_best)
    score = torch.where(valid, ncc + weight * support, torch.full_like(ncc, -1e9))
    best, k = score.max(0)
    best_ncc = ncc.gather(0, k[None])[0]
    depth = hyps.gather(0, k[None])[0]
    if refine_hypotheses > 1 and bool((best > -1e8).any()):
        # the splatted depth is that of a neighbour's point somewhere inside the pixel, not at its
        # centre: a short per-pixel sweep around it (NCC only) restores the sub-pixel answer
        d0 = torch.where(best > -1e8, depth, ref)
        offs = torch.linspace(-refine_rel, refine_rel, refine_hypotheses, device=d0.device).view(-1, 1, 1)
        inv_r = (1.0 / d0)[None] * (1.0 + offs)
        score_r = sweep.fine.aggregate(r, sources, inv_r, sweep.num_best)
        frac, best_r, _ = winner(score_r)
        inv_new = (1.0 / d0) * (1.0 - refine_rel + frac * (2 * refine_rel / (refine_hypotheses - 1)))
        better = best_r > best_ncc
        depth = torch.where(better, 1.0 / inv_new, depth)
        best_ncc = torch.where(better, best_r, best_ncc)
    _, _, varI = sweep.fine.ref_stats(r)
    ok = (best > -1e8) & (best_ncc >= min_ncc) & sweep.fine.tensors(r)[1] & (varI[0] >= min_texture**2)
    return DepthMap(depth=torch.where(ok, depth, torch.zeros_like(depth)),
                    ncc=torch.where(ok, best_ncc, torch.zeros_like(best_ncc)))


def geometric_passes(sweep: PlaneSweep, depths, sources: list[list[int]], neighbours: list[list[int]], *, passes: int,
                     min_ncc: float, min_texture: float, rel_tol: float, weight: float, max_support: int,
                     median_px: int = 0, progress=None) -> list[int]:
    """Run ``passes`` geometric passes over every view, replacing the maps of ``depths`` in place.

    Args:
        depths: a :class:`~pipeline.dense.stream.DepthStore` holding the photometric maps.
        neighbours: per view, the maps whose depths are offered as hypotheses.
        median_px: median filter of each new map (0 = off), as after the sweep.
        progress: optional wrapper of the view iterator (e.g. :func:`pipeline.log.progress`).

    Returns:
        Valid pixels of each view's final map.
    """
    from pipeline.dense.stream import DepthStore

    model = sweep.model
    n = len(model.views)
    pix = pixel_grid(sweep.h, sweep.w, sweep.device)
    K = sweep.fine.K
    T = [v.cam_from_world for v in model.views]
    valid = [int((depths[i] > 0).sum()) for i in range(n)] if passes <= 0 else [0] * n
    for p in range(passes):
        nxt = DepthStore(Path(depths.folder) / f".geometric_pass{p}", depths.names, depths.shape, depths.device)
        it = range(n) if progress is None else progress(range(n), total=n, desc=f"geometric pass {p + 1}")
        for r in it:
            own = depths[r]
            cands = [splat_depth(depths[j], K[j], T[j], K[r], T[r], pix) for j in neighbours[r]]
            if not sources[r] or not cands:
                nxt.put(r, own)
                valid[r] = int((own > 0).sum())
                continue
            dm = geometric_depth(sweep, r, sources[r], own, cands, min_ncc=min_ncc, min_texture=min_texture,
                                 rel_tol=rel_tol, weight=weight, max_support=max_support,
                                 refine_rel=rel_tol / 2)
            d = dm.depth
            if median_px in (3, 5):
                from pipeline.dense.stage import median_filtered

                d = median_filtered(d, median_px)
            nxt.put(r, d)
            valid[r] = int((d > 0).sum())
        for r in range(n):  # the new maps become the store's maps
            os.replace(nxt.path(r), depths.path(r))
        depths.clear()
        nxt.folder.rmdir()
    return valid
