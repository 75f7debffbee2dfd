"""Plane-sweep multi-view stereo in torch (CPU, or the same code on CUDA).

For a reference view and its source views the sweep tests inverse-depth hypotheses: each
hypothesis is a fronto-parallel plane, and the plane-induced homography maps reference pixels
``p`` to source pixels ``K_s (R p~ + invd t)`` with ``p~ = K_r^-1 p``. The cost is a windowed
normalised cross-correlation (box filters) of the reference and the warped source, computed for
all hypotheses at once as a (D, H, W) tensor, averaged over the best ``k`` sources per pixel,
winner-take-all with a parabola through the neighbouring hypotheses, then a second, per-pixel
sweep around the first answer. Depth maps are filtered by NCC, texture and geometric consistency
with neighbouring depth maps, and fused into one cloud of consistently seen points.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from pipeline.dense.views import VIEW_CACHE, SparseModel, View


def box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x k window of each slice of a (B, H, W) tensor (borders reflected).

    On the CPU this runs OpenCV's running-sum box filter per slice (SIMD; ~30x faster than
    ``avg_pool2d`` there); on other devices ``avg_pool2d``.
    """
    if x.device.type == "cpu" and x.dtype == torch.float32:
        xn = x.contiguous().numpy()
        out = np.empty_like(xn)
        for i in range(xn.shape[0]):
            cv2.boxFilter(xn[i], -1, (k, k), dst=out[i], normalize=True, borderType=cv2.BORDER_REFLECT_101)
        return torch.from_numpy(out)
    xp = F.pad(x.unsqueeze(1), (k // 2,) * 4, mode="reflect")
    return F.avg_pool2d(xp, k, stride=1).squeeze(1)


def relative_pose(ref: View, src: View) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of ``src_from_ref``."""
    T = src.cam_from_world @ np.linalg.inv(ref.cam_from_world)
    return T[:3, :3], T[:3, 3]


def pixel_grid(h: int, w: int, device) -> torch.Tensor:
    """(3, H*W) homogeneous pixel centres in COLMAP convention (i + 0.5)."""
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float32, device=device) + 0.5,
        torch.arange(w, dtype=torch.float32, device=device) + 0.5,
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, device=device)])


def highpass(gray: np.ndarray, valid: np.ndarray, sigma_px: float) -> np.ndarray:
    """``gray`` minus its Gaussian-weighted local mean over the ``valid`` pixels (float32).

    The endoscope's light moves with the camera, so the shading of the wall (dark towards the
    lumen, bright near the tip) stays nearly where it is in the image while the tissue moves.
    On weak texture a matching window then sees mostly that shading gradient, and a depth that
    barely moves the window (far away, small parallax) correlates best. A symmetric low-pass
    reproduces a linear gradient exactly, so subtracting it leaves the texture and not the
    shading; the mean is taken over valid pixels only (no edge at the mask).
    """
    m = valid.astype(np.float32)
    num = cv2.GaussianBlur(gray.astype(np.float32) * m, (0, 0), sigma_px)
    den = cv2.GaussianBlur(m, (0, 0), sigma_px)
    return np.where(valid, gray - num / np.maximum(den, 1e-6), 0.0).astype(np.float32)


@dataclass
class DepthMap:
    """Depth of one view at working resolution; 0 where invalid."""

    depth: torch.Tensor
    """(H, W) depth, SfM units (0 = none)."""
    ncc: torch.Tensor
    """(H, W) aggregated NCC of the answer."""


class SweepLevel:
    """The views of a :class:`SparseModel` at one resolution, ready for plane-sweep warps.

    Source images are stored as two channels, grey x valid and valid, with a one-pixel zero
    border: a warp whose bilinear footprint touches a pixel outside the image or the mask reads
    a validity below 1 and gets NCC -1. (NaN markers would be cheaper but OpenCV's running-sum
    box filter carries a NaN along the whole row.)
    """

    def __init__(self, model: SparseModel, device: torch.device, scale: float = 1.0, window: int = 5,
                 highpass_px: float = 0.0):
        self.model = model
        self.device = device
        self.window = window if window % 2 else window + 1
        self.highpass_px = float(highpass_px) * scale  # the same image content at every level
        h0, w0 = model.views[0].shape
        self.h, self.w = max(8, int(round(h0 * scale))), max(8, int(round(w0 * scale)))
        sx, sy = self.w / w0, self.h / h0
        self.K = []
        for v in model.views:
            K = v.K.copy()
            K[0] *= sx
            K[1] *= sy
            self.K.append(K)
        self.pix = pixel_grid(self.h, self.w, device)
        self._stats: dict = {}
        self._tensors: OrderedDict[int, tuple] = OrderedDict()  # least recently used first

    def tensors(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(grey (H, W), valid (H, W) bool, padded (1, 2, H+2, W+2)) of view ``i`` at this level.

        Made on first use and kept for the ``VIEW_CACHE`` most recently used views only, so the
        memory does not grow with the number of views.
        """
        if i in self._tensors:
            self._tensors.move_to_end(i)
            return self._tensors[i]
        g, m = self.model.views[i].gray, self.model.views[i].mask.astype(np.float32)
        h0, w0 = self.model.views[i].shape
        if (self.w, self.h) != (w0, h0):
            g = cv2.resize(g, (self.w, self.h), interpolation=cv2.INTER_AREA)
            m = cv2.resize(m, (self.w, self.h), interpolation=cv2.INTER_AREA)
        valid = m > 0.999
        if self.highpass_px > 0:
            g = highpass(g, valid, self.highpass_px)
        pad = np.zeros((2, self.h + 2, self.w + 2), np.float32)
        pad[0, 1:-1, 1:-1] = np.where(valid, g, 0)
        pad[1, 1:-1, 1:-1] = valid
        out = (torch.from_numpy(np.ascontiguousarray(g)).to(self.device), torch.from_numpy(valid).to(self.device),
               torch.from_numpy(pad).to(self.device)[None])
        self._tensors[i] = out
        while len(self._tensors) > VIEW_CACHE:
            self._tensors.popitem(last=False)
        return out

    def ref_stats(self, r: int):
        """(image, window mean, window variance) of view ``r``, each (1, H, W)."""
        if r not in self._stats:
            I = self.tensors(r)[0][None]
            mu = box(I, self.window)
            var = (box(I * I, self.window) - mu * mu).clamp_min(0)
            self._stats = {r: (I, mu, var)}
        return self._stats[r]

    def ncc_volume(self, r: int, s: int, invd: torch.Tensor) -> torch.Tensor:
        """NCC of reference ``r`` and source ``s`` for hypotheses ``invd`` -> (D, H, W).

        Args:
            invd: (D, 1, 1) planes or (D, H, W) per-pixel inverse depths.

        -1 where the warp leaves the source image or mask, or lands behind the source camera.
        """
        ref, src = self.model.views[r], self.model.views[s]
        R, t = relative_pose(ref, src)
        h, w = self.h, self.w
        # grid_sample coordinates of the padded source: g = 2 (u + 1) / (W + 2) - 1
        S2G = np.array([[2.0 / (w + 2), 0, 2.0 / (w + 2) - 1], [0, 2.0 / (h + 2), 2.0 / (h + 2) - 1], [0, 0, 1]])
        A = torch.from_numpy((S2G @ self.K[s] @ R @ np.linalg.inv(self.K[r])).astype(np.float32)).to(self.device)
        b = torch.from_numpy((S2G @ self.K[s] @ t).astype(np.float32)).to(self.device)
        D = invd.shape[0]
        a = A @ self.pix  # (3, HW)
        inv = invd.reshape(D, -1, 1)  # (D, HW or 1, 1)
        z = (a[2][None, :, None] + inv * b[2]).clamp_(min=1e-6)  # behind the camera -> far outside
        grid = (a[:2].T.contiguous()[None] + inv * b[:2]).div_(z).contiguous()  # (D, HW, 2)
        S = F.grid_sample(self.tensors(s)[2], grid.view(1, D * h, w, 2), mode="bilinear", padding_mode="zeros", align_corners=False)
        invalid = (S[0, 1] < 0.999).view(D, h, w)
        S = S[0, 0].view(D, h, w)
        I, muI, varI = self.ref_stats(r)
        k = self.window
        muS = box(S, k)
        varS = box(S * S, k).sub_(muS * muS).clamp_(min=0)
        cov = box(S.mul_(I), k).sub_(muS.mul_(muI))
        return cov.div_(varS.mul_(varI).add_(1e-3).sqrt_()).masked_fill_(invalid, -1.0)

    def aggregate(self, r: int, sources: list[int], invd: torch.Tensor, num_best: int) -> torch.Tensor:
        """Mean NCC over the ``num_best`` best sources per pixel and hypothesis, (D, H, W).

        """
        k = max(1, min(num_best, len(sources)))
        if k == 1:
            acc = None
            for s in sources:
                v = self.ncc_volume(r, s, invd)
                acc = v if acc is None else torch.maximum(acc, v, out=acc)
            return acc
        if k == 2:  # running best two, elementwise (topk over a stacked volume is slow on CPU)
            b1 = b2 = None
            for s in sources:
                v = self.ncc_volume(r, s, invd)
                if b1 is None:
                    b1 = v
                    b2 = torch.full_like(v, -1.0)
                    continue
                lo = torch.minimum(b1, v)
                torch.maximum(b1, v, out=b1)
                torch.maximum(b2, lo, out=b2)
            return b1.add_(b2).mul_(0.5)
        vols = torch.stack([self.ncc_volume(r, s, invd) for s in sources])
        return torch.topk(vols, k, dim=0).values.mean(0)


def winner(score: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Winner-take-all over hypotheses with a parabola through the neighbours of the best.

    Args:
        score: (D, H, W), larger = better.

    Returns:
        (fractional index (H, W), best score (H, W), integer index (H, W)).
    """
    D = score.shape[0]
    best, idx = score.max(0)
    im = (idx - 1).clamp(0, D - 1)
    ip = (idx + 1).clamp(0, D - 1)
    sm = score.gather(0, im[None])[0]
    sp = score.gather(0, ip[None])[0]
    denom = sm - 2 * best + sp
    off = torch.where(denom < -1e-6, 0.5 * (sm - sp) / denom.clamp(max=-1e-6), torch.zeros_like(denom))
    off = torch.where((idx == 0) | (idx == D - 1), torch.zeros_like(off), off.clamp(-0.5, 0.5))
    return idx.float() + off, best, idx


class PlaneSweep:
    """Coarse-to-fine plane sweep: fronto-parallel planes at a coarse level, then a per-pixel
    sweep around the upsampled answer at full working resolution."""

    def __init__(self, model: SparseModel, device: torch.device, window: int = 5, num_best: int = 2, coarse_scale: float = 0.5,
                 highpass_px: float = 0.0):
        self.model = model
        self.device = device
        self.num_best = num_best
        self.fine = SweepLevel(model, device, 1.0, window, highpass_px)
        self.coarse = SweepLevel(model, device, coarse_scale, max(3, window), highpass_px) if coarse_scale < 1 else self.fine
        self.h, self.w = self.fine.h, self.fine.w

    def depth(
        self,
        r: int,
        sources: list[int],
        depth_min: float,
        depth_max: float,
        num_hypotheses: int,
        num_refine: int,
        refine_steps: float,
        min_ncc: float,
        min_texture: float,
        refine_passes: int = 1,
    ) -> DepthMap:
        """Depth map of view ``r`` from ``sources`` within [depth_min, depth_max]."""
        inv_lo, inv_hi = 1.0 / depth_max, 1.0 / depth_min
        D = num_hypotheses
        step = (inv_hi - inv_lo) / (D - 1)
        planes = torch.linspace(inv_lo, inv_hi, D, device=self.device).view(D, 1, 1)
        score = self.coarse.aggregate(r, sources, planes, self.num_best)
        frac, best, idx = winner(score)
        inv = inv_lo + frac * step
        at_edge = ((idx == 0) | (idx == D - 1)).float()
        if self.coarse is not self.fine:
            size = (self.fine.h, self.fine.w)
            inv = F.interpolate(inv[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]
            best = F.interpolate(best[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]
            at_edge = F.interpolate(at_edge[None, None], size=size, mode="nearest")[0, 0]
        at_edge = at_edge > 0.5
        if num_refine > 1:
            offs = torch.linspace(-refine_steps, refine_steps, num_refine, device=self.device) * step
            rstep = float(offs[1] - offs[0])
            redge = None
            for p in range(max(1, refine_passes)):
                invd_r = (inv[None] + offs.view(-1, 1, 1)).clamp_min(inv_lo * 0.5)
                score_r = self.fine.aggregate(r, sources, invd_r, self.num_best)
                frac_r, best_p, idx_r = winner(score_r)
                inv_p = (inv - refine_steps * step + frac_r * rstep).clamp_min(inv_lo * 0.5)
                edge_p = (idx_r == 0) | (idx_r == num_refine - 1)
                if redge is None:
                    inv, best, redge = inv_p, best_p, edge_p
                else:
                    # a pixel whose best lay on the edge of its refinement range (the coarse answer was
                    # off by more than refine_steps) is swept again around that edge; the others keep theirs
                    inv = torch.where(redge, inv_p, inv)
                    best = torch.where(redge, best_p, best)
                    redge = redge & edge_p
                if not bool((redge & ~at_edge).any()):
                    break
            at_edge |= redge
        _, _, varI = self.fine.ref_stats(r)
        ok = (best >= min_ncc) & ~at_edge & self.fine.tensors(r)[1] & (varI[0] >= min_texture**2)
        depth = torch.where(ok, 1.0 / inv, torch.zeros_like(inv))
        return DepthMap(depth=depth, ncc=torch.where(ok, best, torch.zeros_like(best)))


@dataclass
class FusedPoints:
    xyz: np.ndarray
    """(N, 3) world points, SfM units."""
    rgb: np.ndarray
    """(N, 3) uint8."""
    normals: np.ndarray
    """(N, 3) unit normals, towards the camera that saw the point."""
    num_views: np.ndarray
    """(N,) number of depth maps that agree (own view included)."""
    max_angle_deg: np.ndarray
    """(N,) largest angle between the rays of agreeing views."""
    accepted_per_view: list[int] | None = None
    """Pixels of each depth map (in view order) that passed the consistency check."""


def depth_normals(depth: torch.Tensor, Kinv: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) camera-frame normals of a depth map, facing the camera (zeros where undefined)."""
    h, w = depth.shape
    X = (Kinv @ pix).T.reshape(h, w, 3) * depth[..., None]
    dx = torch.zeros_like(X)
    dy = torch.zeros_like(X)
    dx[:, 1:-1] = X[:, 2:] - X[:, :-2]
    dy[1:-1] = X[2:] - X[:-2]
    n = torch.cross(dx, dy, dim=-1)
    good = (depth > 0)
    good[:, 1:-1] &= (depth[:, 2:] > 0) & (depth[:, :-2] > 0)
    good[1:-1] &= (depth[2:] > 0) & (depth[:-2] > 0)
    good[0] = good[-1] = False
    good[:, 0] = good[:, -1] = False
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    flip = (n * X).sum(-1) > 0
    n = torch.where(flip[..., None], -n, n)
    return torch.where(good[..., None], n, torch.zeros_like(n))


class _Cameras(NamedTuple):
    """Per view, the float32 intrinsics and poses the fusion projects with."""

    K: list[torch.Tensor]
    Kinv: list[torch.Tensor]
    T: list[torch.Tensor]
    """cam_from_world, (4, 4)."""
    Tinv: list[torch.Tensor]
    """world_from_cam, (4, 4)."""


def _cameras(views: list[View], device) -> _Cameras:
    """The :class:`_Cameras` of ``views``, on ``device``."""
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(device)  # noqa: E731
    K = [f32(v.K) for v in views]
    Kinv = [f32(np.linalg.inv(v.K)) for v in views]
    T = [f32(v.cam_from_world) for v in views]
    Tinv = [f32(np.linalg.inv(v.cam_from_world)) for v in views]
    return _Cameras(K, Kinv, T, Tinv)


def _confirmations(r: int, neighbours_r: list[int], Xw: torch.Tensor, p: torch.Tensor, d_r: torch.Tensor, depths,
                   cams: _Cameras, shape: tuple[int, int], max_reproj_px: float,
                   max_rel_depth: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """How the depth maps of ``neighbours_r`` confirm the world points ``Xw`` (3, M) of view ``r``.

    ``p`` (3, M) are their pixels and ``d_r`` (M,) their depths. Returns the sum of the own point
    and the confirming back-projections (3, M), their count (M,) and the cosine of the widest
    angle between the own ray and a confirming view's ray (M,).
    """
    h, w = shape
    K, Kinv, T, Tinv = cams
    acc = Xw.clone()
    cnt = torch.ones_like(d_r)
    ray_r = Xw - Tinv[r][:3, 3:]
    ray_r = ray_r / ray_r.norm(dim=0, keepdim=True).clamp_min(1e-12)
    min_cos = torch.ones_like(d_r)
    # world -> camera r, for the back-projections of the neighbours
    for n in neighbours_r:
        xn = K[n] @ (T[n][:3, :3] @ Xw + T[n][:3, 3:])
        zn = xn[2]
        un = xn[0] / zn.clamp_min(1e-9)
        vn = xn[1] / zn.clamp_min(1e-9)
        grid = torch.stack([un * (2.0 / w) - 1, vn * (2.0 / h) - 1], -1).view(1, 1, -1, 2)
        dn = F.grid_sample(depths[n][None, None], grid, mode="nearest", padding_mode="zeros", align_corners=False).view(-1)
        Xw2 = Tinv[n][:3, :3] @ ((Kinv[n] @ torch.stack([un, vn, torch.ones_like(un)])) * dn) + Tinv[n][:3, 3:]
        xr2 = K[r] @ (T[r][:3, :3] @ Xw2 + T[r][:3, 3:])
        zr2 = xr2[2]
        zc = zr2.clamp_min(1e-9)
        err2 = (xr2[0] / zc - p[0]) ** 2 + (xr2[1] / zc - p[1]) ** 2
        good = (zn > 0) & (dn > 0) & (err2 < max_reproj_px**2) & ((zr2 - d_r).abs() < max_rel_depth * d_r)
        acc += Xw2 * good
        cnt += good
        ray_n = Xw - Tinv[n][:3, 3:]
        cosang = (ray_r * ray_n).sum(0) / ray_n.norm(dim=0).clamp_min(1e-12)
        min_cos = torch.where(good, torch.minimum(min_cos, cosang), min_cos)
    return acc, cnt, min_cos


def _accepted_map(shape: tuple[int, int], sel: torch.Tensor, keep: torch.Tensor, d_r: torch.Tensor,
                  device) -> torch.Tensor:
    """(H, W) depth map holding the depths ``d_r`` of the kept pixels ``sel[keep]`` only (0 elsewhere)."""
    h, w = shape
    acc_map = torch.zeros(h * w, device=device)
    acc_map[sel[keep]] = d_r[keep]
    return acc_map.view(h, w)


def _view_points(view: View, depth: torch.Tensor, sel: torch.Tensor, keep: torch.Tensor, acc: torch.Tensor,
                 cnt: torch.Tensor, min_cos: torch.Tensor, Kinv_r: torch.Tensor, Tinv_r: torch.Tensor, pix: torch.Tensor,
                 device) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xyz, rgb, world normals, num_views, max_angle_deg) of the kept pixels ``sel[keep]`` of ``view``."""
    nrm = depth_normals(depth, Kinv_r, pix).reshape(-1, 3)[sel][keep]
    rgb = torch.from_numpy(view.color.reshape(-1, 3)).to(device)[sel][keep]
    return ((acc[:, keep] / cnt[keep]).T.cpu().numpy(), rgb.cpu().numpy(), (nrm @ Tinv_r[:3, :3].T).cpu().numpy(),
            cnt[keep].cpu().numpy().astype(np.int32), np.degrees(np.arccos(np.clip(min_cos[keep].cpu().numpy(), -1, 1))))


def _fused_points(parts: list[tuple], accepted: list[int], sink) -> FusedPoints:
    """The :class:`FusedPoints` of the views' ``parts`` (in view order), or of ``sink`` when given."""
    if sink is not None:
        xyz, rgb, nrm, cnt, ang = sink.result()
        return FusedPoints(xyz, rgb, nrm, cnt, ang, accepted)
    if not parts:
        z = np.zeros((0, 3))
        return FusedPoints(z, z.astype(np.uint8), z, np.zeros(0, np.int32), np.zeros(0), accepted)
    out_xyz, out_rgb, out_n, out_cnt, out_ang = zip(*parts, strict=True)
    return FusedPoints(
        xyz=np.concatenate(out_xyz).astype(np.float64),
        rgb=np.concatenate(out_rgb),
        normals=np.concatenate(out_n).astype(np.float64),
        num_views=np.concatenate(out_cnt),
        max_angle_deg=np.concatenate(out_ang),
        accepted_per_view=accepted,
    )


def fuse(
    model: SparseModel,
    depths: list[torch.Tensor],
    neighbours: list[list[int]],
    min_consistent: int,
    max_reproj_px: float,
    max_rel_depth: float,
    device,
    sink=None,
    accepted_out=None,
    min_angle_deg: float = 0.0,
) -> FusedPoints:
    """Points of each depth map that at least ``min_consistent`` neighbouring maps confirm.

    A pixel of view r with depth d is confirmed by view n when its point projects into n, the
    depth of n there back-projects to a point that projects back into r within ``max_reproj_px``
    of the pixel and with a depth within ``max_rel_depth`` x d. The fused point is the mean of
    the confirming back-projections and the pixel's own point. With ``min_angle_deg`` > 0 a point
    is also dropped when the widest angle between its own ray and a confirming view's ray is
    smaller: such a point is triangulated by too short a baseline for its depth to be trusted
    (its depth error grows as 1 / angle, and the depth tolerance, relative, lets it through).

    ``depths`` is any sequence of (H, W) tensors (a :class:`~pipeline.dense.stream.DepthStore`
    reads them from disk); with ``sink`` (a :class:`~pipeline.dense.stream.VoxelAccumulator`)
    each view's points are merged into its voxel grid as they come instead of being collected.
    ``accepted_out(r, depth)`` receives each view's depth map reduced to its accepted pixels.
    """
    views = model.views
    h, w = depths[0].shape
    pix = pixel_grid(h, w, device)
    parts = []
    accepted = [0] * len(views)
    cams = _cameras(views, device)
    for r, vr in enumerate(views):
        d_full = depths[r].reshape(-1)
        sel = torch.nonzero(d_full > 0).squeeze(1)
        if sel.numel() == 0:
            if accepted_out is not None:
                accepted_out(r, torch.zeros(h, w, device=device))
            continue
        p = pix[:, sel]
        d_r = d_full[sel]
        Xw = cams.Tinv[r][:3, :3] @ ((cams.Kinv[r] @ p) * d_r) + cams.Tinv[r][:3, 3:]  # (3, M) world
        acc, cnt, min_cos = _confirmations(r, neighbours[r], Xw, p, d_r, depths, cams, (h, w), max_reproj_px,
                                           max_rel_depth)
        keep = cnt >= 1 + min_consistent
        if min_angle_deg > 0:
            keep &= min_cos <= float(np.cos(np.radians(min_angle_deg)))
        accepted[r] = int(keep.sum())
        if accepted_out is not None:
            accepted_out(r, _accepted_map((h, w), sel, keep, d_r, device))
        if not bool(keep.any()):
            continue
        part = _view_points(vr, depths[r], sel, keep, acc, cnt, min_cos, cams.Kinv[r], cams.Tinv[r], pix, device)
        if sink is not None:
            sink.add(*part)
        else:
            parts.append(part)
    return _fused_points(parts, accepted, sink)
