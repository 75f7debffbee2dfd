"""Dense optical-flow tracks for SfM on low-texture tissue.

SIFT finds ~300 keypoints on a 640x360 sinus frame; optical flow follows the smooth mucosa
wherever it has any gradient. The tracker keeps one set of keypoints per frame that is SHARED by
every pair the frame takes part in, so COLMAP's correspondence graph links them into tracks that
span many frames (per-pair keypoints would give two-view tracks, which do not help the mapper):

1. frame 0 is seeded with the best corner (largest minimum eigenvalue of the structure tensor)
   of each ``grid_px`` cell inside the mask;
2. every point of frame ``i`` is moved into frame ``i+1`` by DIS optical flow (OpenCV), its end
   point refined (``refine_lk_px``) by :func:`gain_lk`, a fit that allows the patch to brighten
   or darken (the tip light moves with the scope), and kept
   only where the backward flow brings it back within ``fb_max_px`` (forward-backward check)
   and both ends lie in the masks (the checks of whether two frames overlap at all count the
   points consistent within ``overlap_fb_px``); survivors become keypoints of frame ``i+1`` with the same
   track id, at their sub-pixel position;
3. grid cells of frame ``i+1`` left empty are seeded anew; a tracked point that falls into a cell
   already taken by an older track is dropped (tracks converge where the view recedes);
4. with ``anchor_lk_px`` > 0, a point tracked for two or more steps is re-aligned to its patch in
   the frame where its track began (Lucas-Kanade from that frame, started at the chained
   position): chaining frame-to-frame flow adds up each step's error, the anchor does not (the
   drift correction of template tracking). A point the anchor moves by more than
   ``anchor_max_shift_px``, or cannot follow, ends its track.

Two frames ``i < j`` with ``j - i <= window`` are matched by their common track ids. The
matches are raw: geometric verification (pycolmap) decides which survive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class FlowTracks:
    """Keypoints per frame and the track each one belongs to.

    Attributes:
        keypoints: per frame, (K_i, 2) float32 pixel positions (OpenCV convention: pixel
            centres at integers).
        track_ids: per frame, (K_i,) int64 track id of each keypoint (unique within a frame).
        fb_error_px: per consecutive pair ``(i, i+1)``, the median forward-backward error of the
            accepted points.
        survived: per consecutive pair, the fraction of frame ``i``'s points that survived.
    """

    keypoints: list[np.ndarray] = field(default_factory=list)
    track_ids: list[np.ndarray] = field(default_factory=list)
    fb_error_px: list[float] = field(default_factory=list)
    survived: list[float] = field(default_factory=list)

    def matches(self, i: int, j: int) -> np.ndarray:
        """(M, 2) uint32 indices into keypoints[i], keypoints[j] of their common tracks."""
        common, ia, ib = np.intersect1d(self.track_ids[i], self.track_ids[j], assume_unique=True, return_indices=True)
        return np.stack([ia, ib], 1).astype(np.uint32) if len(common) else np.zeros((0, 2), np.uint32)

    def mean_track_length(self) -> float:
        """Mean number of frames per track (tracks seen in one frame only excluded)."""
        if not self.track_ids:
            return 0.0
        _, counts = np.unique(np.concatenate(self.track_ids), return_counts=True)
        counts = counts[counts > 1]
        return float(counts.mean()) if len(counts) else 0.0


def dis_flow(preset: str = "medium"):
    """A DIS optical-flow object of the named preset (``ultrafast``, ``fast``, ``medium``)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown DIS preset {preset!r}; use one of {', '.join(PRESETS)}")
    return cv2.DISOpticalFlow_create(PRESETS[preset])


def fill_masked(gray: np.ndarray, mask: np.ndarray, sigma_px: float = 3.0, levels: int = 4) -> np.ndarray:
    """``gray`` with the pixels outside ``mask`` replaced by a smooth extension of the inside.

    Optical flow sees the whole image: the edge of the field of view and the holes cut for
    specular highlights are strong structures that stay put (or move with the light) while the
    tissue moves, and on weak texture they pull the flow of the nearby tissue towards zero. The
    masked pixels are filled by normalised convolution (Gaussian-weighted mean of the valid
    pixels), ``sigma_px`` doubling per level where the finer level has no valid pixel near.
    """
    m = mask.astype(np.float32)
    if m.all() or not m.any():
        return gray
    g = gray.astype(np.float32) * m
    fill = np.zeros_like(g)
    have = np.zeros(g.shape, bool)
    sigma = float(sigma_px)
    for _ in range(levels):
        den = cv2.GaussianBlur(m, (0, 0), sigma)
        num = cv2.GaussianBlur(g, (0, 0), sigma)
        new = (den > 0.05) & ~have
        fill[new] = num[new] / den[new]
        have |= new
        sigma *= 2.0
    if not have.all():  # farther than the coarsest level reaches: the mean of the valid pixels
        fill[~have] = float(g.sum() / m.sum())
    return np.where(mask, gray, np.clip(np.round(fill), 0, 255).astype(gray.dtype))


def _sample(flow: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear sample of an (H, W, 2) flow at (N, 2) points (OpenCV pixel convention)."""
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2), np.float32)
    # remap wants a 2-D map of < 32767 per side: lay the points out in rows of 1024
    cols = min(n, 1024)
    rows = -(-n // cols)
    m = np.zeros((rows * cols, 2), np.float32)
    m[:n] = pts
    m = m.reshape(rows, cols, 2)
    fx = cv2.remap(flow[..., 0], m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    fy = cv2.remap(flow[..., 1], m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.stack([fx.ravel()[:n], fy.ravel()[:n]], 1)


def _patches(img: np.ndarray, pts: np.ndarray, radius: int) -> np.ndarray:
    """(N, (2r+1)^2) float32 bilinear patches of ``img`` centred on ``pts``."""
    d = np.arange(-radius, radius + 1, dtype=np.float32)
    dx, dy = np.meshgrid(d, d)
    mx = (pts[:, 0:1] + dx.ravel()[None]).astype(np.float32)
    my = (pts[:, 1:2] + dy.ravel()[None]).astype(np.float32)
    return cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def patch_ncc(a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray, radius: int = 3) -> np.ndarray:
    """Normalised cross-correlation of the patches around ``pa`` in ``a`` and ``pb`` in ``b``; (N,).

    Invariant to gain and offset (lighting falloff); a flat patch scores 0.
    """
    if len(pa) == 0:
        return np.zeros(0, np.float32)
    out = np.empty(len(pa), np.float32)
    for s in range(0, len(pa), 4096):  # remap maps must stay < 32767 wide
        x = _patches(a, pa[s : s + 4096], radius)
        y = _patches(b, pb[s : s + 4096], radius)
        x -= x.mean(1, keepdims=True)
        y -= y.mean(1, keepdims=True)
        den = np.sqrt((x * x).sum(1) * (y * y).sum(1))
        out[s : s + 4096] = np.where(den > 1e-6, (x * y).sum(1) / np.maximum(den, 1e-6), 0.0)
    return out


def _inside(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    x = np.round(pts[:, 0]).astype(np.int64)
    y = np.round(pts[:, 1]).astype(np.int64)
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.zeros(len(pts), bool)
    out[ok] = mask[y[ok], x[ok]]
    return out


def _cells(pts: np.ndarray, grid_px: int, w: int) -> np.ndarray:
    cx = np.floor(pts[:, 0] / grid_px).astype(np.int64)
    cy = np.floor(pts[:, 1] / grid_px).astype(np.int64)
    return cy * (w // grid_px + 2) + cx


def grid_corners(gray: np.ndarray, mask: np.ndarray, grid_px: int, min_eig: float) -> tuple[np.ndarray, np.ndarray]:
    """Best corner of each ``grid_px`` cell inside ``mask``; returns (points (N, 2), cell ids)."""
    h, w = gray.shape
    eig = cv2.cornerMinEigenVal(gray, 5, 3)
    eig[~mask] = -1.0
    gh, gw = h // grid_px, w // grid_px
    blocks = eig[: gh * grid_px, : gw * grid_px].reshape(gh, grid_px, gw, grid_px).transpose(0, 2, 1, 3)
    blocks = blocks.reshape(gh, gw, grid_px * grid_px)
    arg = blocks.argmax(2)
    best = np.take_along_axis(blocks, arg[..., None], 2)[..., 0]
    gy, gx = np.nonzero(best > min_eig)
    a = arg[gy, gx]
    pts = np.stack([gx * grid_px + a % grid_px, gy * grid_px + a // grid_px], 1).astype(np.float32)
    return pts, _cells(pts, grid_px, w)


@dataclass(frozen=True)
class GainLK:
    """Settings of :func:`gain_lk`, the end-point refinement that allows for a change of brightness."""

    window_px: int = 15
    blur_px: float = 1.5
    iterations: int = 20


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img`` (float32) sampled bilinearly at the (N, K) positions ``x``, ``y``."""
    return cv2.remap(img, x.astype(np.float32, copy=False), y.astype(np.float32, copy=False), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def gain_lk(a: np.ndarray, b: np.ndarray, pts: np.ndarray, start: np.ndarray,
            settings: GainLK = GainLK()) -> tuple[np.ndarray, np.ndarray]:
    """(refined end points (N, 2), kept (N,) bool: finite and within the window of the start) of
    ``pts`` of ``a`` moved to ``b``.

    Gauss-Newton on the window around each point, started at ``start``, of
    ``sum_x w(x) (b(q + x) - alpha a(p + x) - beta)^2`` over the end point ``q`` and a gain
    ``alpha`` and offset ``beta`` of the window. The tip light moves with the scope: as it nears
    the wall, a patch brightens by more than the auto-exposure takes back, and the shading
    field is fixed to the image, not to the tissue. Plain Lucas-Kanade reads that change of
    brightness as motion towards where the frame was darker; on faint texture (real mucosa)
    it shortens the flow of forward motion measurably (``docs/sfm.md``). Both frames are
    smoothed by ``blur_px`` first (sensor noise), the window is Gaussian-weighted.
    """
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    fa, fb = a.astype(np.float32), b.astype(np.float32)
    if settings.blur_px > 0:
        fa = cv2.GaussianBlur(fa, (0, 0), settings.blur_px)
        fb = cv2.GaussianBlur(fb, (0, 0), settings.blur_px)
    gx = cv2.Sobel(fb, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
    gy = cv2.Sobel(fb, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
    r = settings.window_px // 2
    d = np.arange(-r, r + 1, dtype=np.float32)
    dx, dy = (m.ravel()[None] for m in np.meshgrid(d, d))
    wgt = np.exp(-(dx**2 + dy**2) / (2.0 * max(r / 2.0, 0.5) ** 2))  # (1, K)
    start = np.asarray(start, np.float64).reshape(-1, 2)
    out = start.copy()
    ok = np.ones(n, bool)
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    for s in range(0, n, 4096):  # remap maps must stay < 32767 wide
        sl = slice(s, min(s + 4096, n))
        tmpl = _patches(fa, p[sl], r)
        # the template's own normal-equation entries do not change over the iterations
        tw = tmpl * wgt
        t_tt, t_t1, t_11 = (tw * tmpl).sum(1), tw.sum(1), np.full(len(tmpl), wgt.sum())
        q = out[sl]
        gain, offset = np.ones(len(q)), np.zeros(len(q))
        active = np.ones(len(q), bool)
        for _ in range(settings.iterations):
            i = np.nonzero(active)[0]
            if not len(i):
                break
            # sampled in float32 (sums of a window's 225 products lose nothing that matters)
            x, y = (q[i, :1] + dx).astype(np.float32), (q[i, 1:] + dy).astype(np.float32)
            res = _bilinear(fb, x, y) - (gain[i, None] * tmpl[i] + offset[i, None]).astype(np.float32)
            # normal equations of the columns (b_x, b_y, -template, -1), weighted by the window
            bx, by = _bilinear(gx, x, y), _bilinear(gy, x, y)
            wx, wy, rw = bx * wgt, by * wgt, res * wgt
            H = np.empty((len(i), 4, 4))
            H[:, 0, 0], H[:, 1, 1] = (wx * bx).sum(1), (wy * by).sum(1)
            H[:, 0, 1] = H[:, 1, 0] = (wx * by).sum(1)
            H[:, 0, 2] = H[:, 2, 0] = -(wx * tmpl[i]).sum(1)
            H[:, 1, 2] = H[:, 2, 1] = -(wy * tmpl[i]).sum(1)
            H[:, 0, 3] = H[:, 3, 0] = -wx.sum(1)
            H[:, 1, 3] = H[:, 3, 1] = -wy.sum(1)
            H[:, 2, 2], H[:, 3, 3] = t_tt[i], t_11[i]
            H[:, 2, 3] = H[:, 3, 2] = t_t1[i]
            H += 1e-9 * np.eye(4)
            g = np.stack([(rw * bx).sum(1), (rw * by).sum(1), -(rw * tmpl[i]).sum(1), -rw.sum(1)], 1)
            with np.errstate(all="ignore"):
                step = -np.linalg.solve(H, g[..., None])[..., 0]
            q[i] += step[:, :2]
            gain[i] += step[:, 2]
            offset[i] += step[:, 3]
            active[i] = np.linalg.norm(step[:, :2], axis=1) > 0.01  # OpenCV's Lucas-Kanade stops there too
        ok[sl] = np.all(np.isfinite(q), 1) & (np.linalg.norm(q - start[sl], axis=1) < 2.0 * r)
    return out.astype(np.float32), ok


def _flow_engines(preset: str, finest_scale: int | None, refine_lk_px: int, refine_gain: bool = False,
                  refine_blur_px: float = 1.5) -> tuple[cv2.DISOpticalFlow, dict | GainLK | None]:
    """(DIS flow object, end-point refinement: Lucas-Kanade settings, :class:`GainLK`, or None
    when ``refine_lk_px`` is 0) of :func:`track`."""
    dis = dis_flow(preset)
    if finest_scale is not None:
        dis.setFinestScale(int(finest_scale))
    if refine_lk_px <= 0:
        return dis, None
    if refine_gain:
        return dis, GainLK(window_px=int(refine_lk_px), blur_px=float(refine_blur_px))
    return dis, dict(winSize=(refine_lk_px, refine_lk_px), maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                     criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01))


def _flow_pair(dis: cv2.DISOpticalFlow, a: np.ndarray, b: np.ndarray, pts: np.ndarray,
               lk: dict | GainLK | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points ``pts`` of frame ``a`` moved into frame ``b``: (end points (N, 2), forward-backward
    error (N,) px, refinement status (N,) bool).

    DIS flow both ways; with ``lk`` (the :func:`cv2.calcOpticalFlowPyrLK` settings, or a
    :class:`GainLK`) each end point is refined, started from the DIS flow, forwards and back.
    """
    fwd = dis.calc(a, b, None)
    bwd = dis.calc(b, a, None)
    q = pts + _sample(fwd, pts)
    back = q + _sample(bwd, q)
    st = np.ones(len(pts), bool)
    if isinstance(lk, GainLK) and len(pts):
        q, st1 = gain_lk(a, b, pts, q, lk)
        back, st2 = gain_lk(b, a, q, q + _sample(bwd, q), lk)
        st = st1 & st2
    elif lk is not None and len(pts) and len(q):
        q, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, pts.reshape(-1, 1, 2), q.reshape(-1, 1, 2).astype(np.float32), **lk)
        back = q + _sample(bwd, q.reshape(-1, 2)).reshape(-1, 1, 2)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, q, back.astype(np.float32), **lk)
        q, back = q.reshape(-1, 2), back.reshape(-1, 2)
        st = (st1.ravel() > 0) & (st2.ravel() > 0)
    return q, np.linalg.norm(back - pts, axis=1), st


def _pair_checks(a: np.ndarray, b: np.ndarray, mask_b: np.ndarray, pts: np.ndarray, q: np.ndarray, err: np.ndarray,
                 st: np.ndarray, *, fb_max_px: float, overlap_fb_px: float, min_ncc: float, min_agreeing: float,
                 min_survival: float, ncc_radius: int) -> tuple[np.ndarray, float, float]:
    """(accepted (N,) bool, surviving fraction, median forward-backward error of the accepted) of
    the points ``pts`` of ``a`` moved to ``q`` in ``b``.

    A pair whose points mostly disagree (patch NCC) or do not survive does not show the same
    surface twice: every one of its tracks ends.
    """
    # the overlap checks (patch agreement, survival) count the points that are consistent
    # within overlap_fb_px, the threshold they were tuned with; a tighter fb_max_px then only
    # drops less exact observations and cannot by itself end every track of a pair
    ok = st & (err < max(fb_max_px, overlap_fb_px)) & _inside(mask_b, q) & np.all(np.isfinite(q), 1)
    if ok.any():
        idx = np.nonzero(ok)[0]
        ncc = patch_ncc(a, pts[idx], b, q[idx], ncc_radius)
        if np.mean(ncc >= min_ncc) < min_agreeing:
            ok[:] = False
        else:
            ok[idx[ncc < min_ncc]] = False
    if len(ok) and ok.mean() < min_survival:
        ok[:] = False
    survived = float(ok.mean()) if len(ok) else 0.0
    ok &= err < fb_max_px
    return ok, survived, float(np.median(err[ok])) if ok.any() else float("nan")


class _Births:
    """Issues track ids (they grow with time) and remembers the frame each track was born in."""

    def __init__(self) -> None:
        self.first_ids: list[int] = []  # per frame, the first id of the tracks born there
        self.next_id = 0

    def issue(self, n: int) -> np.ndarray:
        """(n,) int64 ids of the tracks born in the next frame."""
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.first_ids.append(self.next_id)
        self.next_id += n
        return ids

    def born(self, ids: np.ndarray) -> np.ndarray:
        """(N,) frame each track of ``ids`` was born in."""
        return np.searchsorted(np.asarray(self.first_ids), ids, side="right") - 1

    def age(self, ids: np.ndarray, frame: int) -> np.ndarray:
        """(N,) frames since each track of ``ids`` was born, at frame ``frame``."""
        return frame - self.born(ids)


def _anchor_align(grays: list[np.ndarray], masks: list[np.ndarray], tracks: FlowTracks, births: _Births,
                  ids: np.ndarray, q: np.ndarray, frame: int, window_px: int,
                  max_shift_px: float, reanchor: dict[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(re-aligned points (N, 2), kept (N,) bool) of the tracks ``ids`` at ``q`` in frame ``frame``.

    The point of each track anchored two or more frames before ``frame`` is aligned by
    Lucas-Kanade from its anchor (in ``tracks``: its first keypoint, in its birth frame) to
    ``frame``, started at ``q``; younger tracks are kept as they are. With ``reanchor`` (track id
    -> anchor frame, updated here), a point the alignment cannot follow keeps its chained
    position and is anchored anew in ``frame`` instead of ending its track.
    """
    out, keep = q.copy(), np.ones(len(q), bool)
    born = births.born(ids)
    if reanchor:
        born = np.array([reanchor.get(int(t), int(b)) for t, b in zip(ids, born)], np.int64)
    lk = dict(winSize=(window_px, window_px), maxLevel=0, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01))
    for f in np.unique(born[born <= frame - 2]):
        sel = np.nonzero(born == f)[0]
        # a frame's track ids are ascending (survivors in id order, then the newly seeded)
        p0 = tracks.keypoints[f][np.searchsorted(tracks.track_ids[f], ids[sel])]
        p1, st, _ = cv2.calcOpticalFlowPyrLK(grays[f], grays[frame], p0.reshape(-1, 1, 2).astype(np.float32),
                                             q[sel].reshape(-1, 1, 2).astype(np.float32).copy(), **lk)
        p1 = p1.reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            good = (st.ravel() > 0) & (np.linalg.norm(p1 - q[sel], axis=1) <= max_shift_px)  # NaN: False
        good[good] = _inside(masks[frame], p1[good])
        out[sel[good]] = p1[good]
        if reanchor is None:
            keep[sel[~good]] = False
        else:
            reanchor.update((int(t), frame) for t in ids[sel[~good]])
    return out, keep


def _one_per_cell(q: np.ndarray, qid: np.ndarray, grid_px: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, track ids, cell ids) with at most one tracked point per grid cell: older tracks
    (smaller id) win, so long tracks live on where tracks converge."""
    order = np.argsort(qid, kind="stable")
    q, qid = q[order], qid[order]
    cells = _cells(q, grid_px, w)
    _, first = np.unique(cells, return_index=True)
    first.sort()
    return q[first], qid[first], cells[first]


def _seed_free_cells(gray: np.ndarray, mask: np.ndarray, taken: np.ndarray, grid_px: int, min_eig: float) -> np.ndarray:
    """(N, 2) best corners of the grid cells of ``gray`` that no tracked point holds (cell ids ``taken``)."""
    new, new_cells = grid_corners(gray, mask, grid_px, min_eig)
    return new[~np.isin(new_cells, taken)]


def track(
    grays: list[np.ndarray],
    masks: list[np.ndarray],
    *,
    grid_px: int = 8,
    fb_max_px: float = 1.0,
    min_eig: float = 1e-4,
    preset: str = "medium",
    finest_scale: int | None = None,
    refine_lk_px: int = 0,
    min_ncc: float = 0.5,
    min_agreeing: float = 0.72,
    min_survival: float = 0.1,
    ncc_radius: int = 5,
    overlap_fb_px: float = 1.0,
    max_track_frames: int = 0,
    fill_masked_px: float = 0.0,
    anchor_lk_px: int = 0,
    anchor_max_shift_px: float = 1.5,
    anchor_renew: bool = False,
    refine_gain: bool = False,
    refine_blur_px: float = 1.5,
) -> FlowTracks:
    """Track grid corners through consecutive frames (see the module docstring).

    Args:
        grays: frames in temporal order, (H, W) uint8.
        masks: (H, W) bool valid-pixel masks, one per frame.
        grid_px: cell size of the keypoint grid (px); at most one keypoint per cell.
        fb_max_px: largest forward-backward error of an accepted point (px).
        max_track_frames: when > 0, a track ends after this many frames (its cell is seeded
            anew), which bounds how much flow error a track adds up.
        overlap_fb_px: forward-backward error (px) under which a point counts as consistent for
            the overlap checks of a pair (``min_agreeing``, ``min_survival``), whatever
            ``fb_max_px``.
        min_eig: smallest minimum eigenvalue of the 5x5 structure tensor of a seeded point
            (OpenCV's normalised units; texture-less pixels are not seeded).
        preset: DIS preset.
        finest_scale: DIS finest pyramid level (0 = full resolution; None = the preset's).
        refine_lk_px: when > 0, refine each flow end point by pyramidal Lucas-Kanade with a
            window of this many pixels (started from the DIS flow), both ways.
        refine_gain: the refinement is :func:`gain_lk` (a gain and offset per window, frames
            smoothed by ``refine_blur_px``) instead of OpenCV's pyramidal Lucas-Kanade.
        refine_blur_px: Gaussian smoothing (px) of the frames for ``refine_gain``.
        fill_masked_px: when > 0, the pixels outside each mask are filled (:func:`fill_masked`,
            this finest smoothing in px) before the flow, the seeding and the patch checks.
        anchor_lk_px: when > 0, re-align each point of a track two or more steps old to the
            track's first keypoint (Lucas-Kanade window of this many px; see the module docstring).
        anchor_max_shift_px: a point the re-alignment moves further than this (px) ends its track.
        anchor_renew: such a point (or one the alignment loses) keeps its chained position and its
            track, anchored anew in this frame.
    """
    if len(grays) != len(masks):
        raise ValueError("one mask per frame")
    dis, lk = _flow_engines(preset, finest_scale, refine_lk_px, refine_gain, refine_blur_px)
    out = FlowTracks()
    if not grays:
        return out
    if fill_masked_px > 0:
        grays = [fill_masked(g, m, fill_masked_px) for g, m in zip(grays, masks)]
    w = grays[0].shape[1]
    births = _Births()
    renewed: dict[int, int] | None = {} if anchor_renew else None
    pts, _ = grid_corners(np.ascontiguousarray(grays[0]), masks[0], grid_px, min_eig)
    ids = births.issue(len(pts))
    out.keypoints.append(pts)
    out.track_ids.append(ids)
    for i in range(len(grays) - 1):
        a, b = np.ascontiguousarray(grays[i]), np.ascontiguousarray(grays[i + 1])
        q, err, st = _flow_pair(dis, a, b, pts, lk)
        ok, survived, fb_error_px = _pair_checks(
            a, b, masks[i + 1], pts, q, err, st, fb_max_px=fb_max_px, overlap_fb_px=overlap_fb_px, min_ncc=min_ncc,
            min_agreeing=min_agreeing, min_survival=min_survival, ncc_radius=ncc_radius)
        out.survived.append(survived)
        out.fb_error_px.append(fb_error_px)
        if max_track_frames > 0:  # end a track after max_track_frames frames (flow drift adds up)
            ok &= births.age(ids, i + 1) < max_track_frames
        if anchor_lk_px > 0 and ok.any():
            idx = np.nonzero(ok)[0]
            q[idx], kept = _anchor_align(grays, masks, out, births, ids[idx], q[idx], i + 1, anchor_lk_px,
                                         anchor_max_shift_px, renewed)
            ok[idx[~kept]] = False
        q, qid, cells = _one_per_cell(q[ok], ids[ok], grid_px, w)
        new = _seed_free_cells(b, masks[i + 1], cells, grid_px, min_eig)
        pts, ids = np.concatenate([q, new]).astype(np.float32), np.concatenate([qid, births.issue(len(new))])
        out.keypoints.append(pts)
        out.track_ids.append(ids)
    return out
