"""Optical-flow tracks: shared keypoints across frames, sub-pixel positions, masks, breaks.

The frames are a textured plane seen by a camera that moves: each frame is the texture warped by
a known homography (translation, zoom, rotation), so every tracked keypoint has a true position.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.sfm.flow import track


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s, a in ((3, 0.6), (9, 1.0), (25, 1.5)):  # soft, mucosa-like blobs at several scales
        n = rng.standard_normal((h // s + 2, w // s + 2)).astype(np.float32)
        img += a * cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / np.ptp(img)
    return (60 + 120 * img).astype(np.uint8)


def _homography(k: int, w: int, h: int) -> np.ndarray:
    """Frame k of a slow drift + zoom + roll about the image centre."""
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    a = np.deg2rad(0.6 * k)
    s = 1.0 + 0.012 * k
    R = np.array([[s * np.cos(a), -s * np.sin(a), 1.7 * k], [s * np.sin(a), s * np.cos(a), 0.9 * k], [0, 0, 1]])
    return np.linalg.inv(c) @ R @ c


def _sequence(n: int, w: int = 240, h: int = 160):
    base = _texture(2 * h, 2 * w, 3)
    off = np.array([[1, 0, w / 2], [0, 1, h / 2], [0, 0, 1.0]])  # the frame looks at the middle of the texture
    frames, Hs = [], []
    for k in range(n):
        H = _homography(k, w, h)  # frame 0 pixel -> frame k pixel
        # frame k pixel p shows texture point off @ inv(H) @ p
        M = off @ np.linalg.inv(H)
        frames.append(cv2.warpPerspective(base, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP))
        Hs.append(H)
    return frames, Hs


def test_tracks_share_keypoints_over_many_frames_at_subpixel_accuracy():
    frames, Hs = _sequence(8)
    h, w = frames[0].shape
    yy, xx = np.mgrid[:h, :w]
    masks = [np.hypot(xx - w / 2, yy - h / 2) < 0.45 * w for _ in frames]
    tr = track(frames, masks, grid_px=8, fb_max_px=0.5)
    assert len(tr.keypoints) == 8 and all(len(k) > 150 for k in tr.keypoints)
    assert tr.mean_track_length() >= 4.0  # tracks span many frames, not two
    # a keypoint of frame 0 and its match in frame 5 are the same texture point
    m = tr.matches(0, 5)
    assert len(m) > 100
    p0 = tr.keypoints[0][m[:, 0]].astype(np.float64)
    p5 = tr.keypoints[5][m[:, 1]].astype(np.float64)
    truth = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), Hs[5]).reshape(-1, 2)
    err = np.linalg.norm(p5 - truth, axis=1)
    assert np.median(err) < 0.3 and np.percentile(err, 95) < 1.0
    # matches of one pair are one-to-one and the same track ids on both sides
    assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
    np.testing.assert_array_equal(tr.track_ids[0][m[:, 0]], tr.track_ids[5][m[:, 1]])
    # every keypoint lies in its frame's mask
    for k, (pts, mask) in enumerate(zip(tr.keypoints, masks)):
        x, y = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
        assert mask[y, x].all(), k


def test_a_cut_ends_the_tracks_and_masked_pixels_get_no_keypoints():
    frames, _ = _sequence(4)
    other = _texture(160, 240, 99)  # a different place: the view jumped
    frames = frames[:2] + [other]
    h, w = other.shape
    masks = [np.ones((h, w), bool) for _ in frames]
    masks[2][:, : w // 2] = False
    tr = track(frames, masks, grid_px=8, fb_max_px=0.5)
    assert tr.survived[0] > 0.8
    # after the cut few tracks survive the forward-backward check (flow on unrelated images)
    assert len(tr.matches(1, 2)) < 0.1 * len(tr.keypoints[1])
    assert (tr.keypoints[2][:, 0] >= w // 2 - 0.5).all()
    # a flat frame gets no seeded keypoints
    flat = [np.full((h, w), 128, np.uint8)] * 2
    tr = track(flat, [np.ones((h, w), bool)] * 2)
    assert len(tr.keypoints[0]) == 0 and len(tr.matches(0, 1)) == 0


def test_a_tight_forward_backward_limit_drops_observations_not_the_overlap_of_a_pair():
    """``fb_max_px`` picks exact observations; whether two frames overlap is judged at ``overlap_fb_px``."""
    frames, _ = _sequence(3)
    rng = np.random.default_rng(0)  # sensor noise spreads the forward-backward errors
    frames = [np.clip(f.astype(np.float32) + rng.normal(0, 6, f.shape), 0, 255).astype(np.uint8) for f in frames]
    h, w = frames[0].shape
    masks = [np.ones((h, w), bool) for _ in frames]
    loose = track(frames, masks, grid_px=8, fb_max_px=1.0)
    tight = track(frames, masks, grid_px=8, fb_max_px=0.1, min_survival=0.75)
    # the overlap of pair (0, 1) is the same (measured 0.86 of the points within 1 px) ...
    assert tight.survived[0] == loose.survived[0] > 0.8
    # ... but only the more exact points go on (measured 317 of 398 matches)
    n_loose, n_tight = len(loose.matches(0, 1)), len(tight.matches(0, 1))
    assert 0.5 * n_loose < n_tight < n_loose
    assert tight.fb_error_px[0] < loose.fb_error_px[0]
    # judged at the tight limit itself (the behaviour before overlap_fb_px), 0.67 of the points
    # survive: below min_survival, so every track of the pair would end
    cut = track(frames, masks, grid_px=8, fb_max_px=0.1, min_survival=0.75, overlap_fb_px=0.1)
    assert len(cut.matches(0, 1)) == 0


def test_tracks_end_after_max_track_frames():
    frames, _ = _sequence(8)
    h, w = frames[0].shape
    masks = [np.ones((h, w), bool) for _ in frames]
    free = track(frames, masks, grid_px=8, fb_max_px=0.5)
    short = track(frames, masks, grid_px=8, fb_max_px=0.5, max_track_frames=3)
    _, counts = np.unique(np.concatenate(short.track_ids), return_counts=True)
    _, free_counts = np.unique(np.concatenate(free.track_ids), return_counts=True)
    assert counts.max() == 3 and free_counts.max() == 8  # unbounded, tracks span all 8 frames
    assert len(short.matches(0, 2)) > 100 and len(short.matches(0, 3)) == 0
    # ended tracks leave their cells to new ones: the frames keep as many keypoints
    assert min(len(k) for k in short.keypoints) >= 0.9 * min(len(k) for k in free.keypoints)


def _static_view(frames):
    """``frames`` seen through a static circular field of view (black outside) with a static
    highlight, as an endoscope image: (frames, masks without the highlight, distance to the mask edge)."""
    h, w = frames[0].shape
    yy, xx = np.mgrid[:h, :w]
    fov = np.hypot(xx - w / 2, yy - h / 2) < 0.45 * w
    blob = np.hypot(xx - 0.62 * w, yy - 0.45 * h) < 6
    out = []
    for f in frames:
        g = f.copy()
        g[~fov], g[blob] = 0, 255
        out.append(g)
    mask = fov & ~(cv2.dilate(blob.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0)
    return out, [mask] * len(out), cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)


def test_fill_masked_keeps_the_tissue_and_removes_the_edge():
    from pipeline.sfm.flow import fill_masked

    frames, _ = _sequence(1)
    (g,), (mask,), _ = _static_view(frames)
    filled = fill_masked(g, mask)
    np.testing.assert_array_equal(filled[mask], g[mask])
    # across the edge of the field of view the image no longer jumps to black
    gx = np.abs(np.diff(filled.astype(np.float32), axis=1))
    edge = mask[:, 1:] ^ mask[:, :-1]
    assert np.median(gx[edge]) < 0.25 * np.median(np.abs(np.diff(g.astype(np.float32), axis=1))[edge])
    assert fill_masked(g, np.ones_like(mask)) is g  # nothing masked: the frame itself


def test_filling_the_masked_pixels_unpins_the_flow_at_a_static_edge():
    """The edge of the field of view and a highlight stay put while the tissue moves; the flow of
    the tissue next to them is pulled towards zero unless the masked pixels are filled."""
    frames, Hs = _sequence(6)
    frames, masks, dist = _static_view(frames)

    def near_edge_p90(fill_px):
        tr = track(frames, masks, grid_px=8, fb_max_px=1.0, fill_masked_px=fill_px)
        errs = []
        for k in range(len(frames) - 1):
            m = tr.matches(k, k + 1)
            p0 = tr.keypoints[k][m[:, 0]].astype(np.float64)
            p1 = tr.keypoints[k + 1][m[:, 1]].astype(np.float64)
            truth = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), Hs[k + 1] @ np.linalg.inv(Hs[k])).reshape(-1, 2)
            near = dist[np.round(p0[:, 1]).astype(int), np.round(p0[:, 0]).astype(int)] < 12
            errs.append(np.linalg.norm(p1 - truth, axis=1)[near])
        e = np.concatenate(errs)
        assert len(e) > 200
        return float(np.quantile(e, 0.9))

    plain, filled = near_edge_p90(0.0), near_edge_p90(3.0)
    # measured: 3.2 px plain, 0.38 px filled
    assert filled < 0.6 and filled < 0.3 * plain


def _noisy_faint_sequence(n: int, noise: float, w: int = 240, h: int = 160):
    """Frames of :func:`_sequence` at a third of its contrast, with fresh sensor noise per frame."""
    base = 60 + (_texture(2 * h, 2 * w, 3).astype(np.float32) - 60) / 3
    off = np.array([[1, 0, w / 2], [0, 1, h / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(0)
    frames, Hs = [], []
    for k in range(n):
        H = _homography(k, w, h)
        f = cv2.warpPerspective(base, off @ np.linalg.inv(H), (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        frames.append(np.clip(f + rng.normal(0, noise, f.shape), 0, 255).astype(np.uint8))
        Hs.append(H)
    return frames, Hs


def _faint_drift():
    """``at(j, **track options)`` -> (tracks from frame 0 still alive in frame j, their median
    error there in px against the true homography) on :func:`_noisy_faint_sequence` frames."""
    frames, Hs = _noisy_faint_sequence(12, noise=2.0)
    h, w = frames[0].shape
    yy, xx = np.mgrid[:h, :w]
    masks = [np.hypot(xx - w / 2, yy - h / 2) < 0.45 * w for _ in frames]

    def at(j, **kw):
        tr = track(frames, masks, grid_px=8, fb_max_px=1.0, preset="ultrafast", finest_scale=0, **kw)
        m = tr.matches(0, j)
        p0 = tr.keypoints[0][m[:, 0]].astype(np.float64)
        pj = tr.keypoints[j][m[:, 1]].astype(np.float64)
        truth = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), Hs[j] @ np.linalg.inv(Hs[0])).reshape(-1, 2)
        return len(m), float(np.median(np.linalg.norm(pj - truth, axis=1))) if len(m) else np.inf

    return at


def test_anchoring_to_the_first_keypoint_stops_the_drift_of_chained_flow():
    """Chained frame-to-frame flow adds up each step's error; re-aligning to the track's first
    keypoint does not (faint texture, per-frame noise: where real tissue is)."""
    error_at = _faint_drift()
    n_chained, e_chained = error_at(10)
    n_anchored, e_anchored = error_at(10, anchor_lk_px=11)
    assert e_chained > 0.9  # the premise: ten chained steps drift by about a pixel
    assert e_anchored < 0.6 * e_chained and e_anchored < 0.7
    assert n_anchored > 0.7 * n_chained  # the anchor ends few tracks here


def test_a_point_the_anchor_cannot_follow_is_anchored_anew_with_renew():
    """``anchor_renew``: a point the anchor cannot follow keeps its chained position and its
    track (anchored anew there) instead of ending it. On faint, noisy texture it keeps every
    track chained flow keeps and still bounds the drift; with a shift limit no alignment can
    meet (0.05 px) anchoring ends every long track, and renewing gives back chained flow."""
    at = _faint_drift()
    n_chained, e_chained = at(10)
    n_renewed, e_renewed = at(10, anchor_lk_px=11, anchor_renew=True)
    # measured: chained 109 tracks at 1.25 px, anchored 101 at 0.49 px, renewed 109 at 0.52 px
    assert n_renewed >= n_chained and e_renewed < 0.6 * e_chained
    assert at(10, anchor_lk_px=11, anchor_max_shift_px=0.05)[0] == 0
    assert at(10, anchor_lk_px=11, anchor_max_shift_px=0.05, anchor_renew=True) == (n_chained, e_chained)


def _lit_pair(d_px: tuple[float, float], w: int = 240, h: int = 160):
    """Faint texture moved by ``d_px`` under a shading that stays fixed to the image (the tip
    light and the vignette move with the scope, the tissue does not): (a, b, mask)."""
    tex = 60 + (_texture(h, w, 5).astype(np.float32) - 60) / 3
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    shade = 0.4 + ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (0.45 * w) ** 2  # rim (nearest wall) brightest
    moved = cv2.warpAffine(tex, np.float32([[1, 0, d_px[0]], [0, 1, d_px[1]]]), (w, h), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REFLECT)
    a = np.clip(tex * shade, 0, 255).astype(np.uint8)
    b = np.clip(moved * shade, 0, 255).astype(np.uint8)
    return a, b, np.hypot(xx - w / 2, yy - h / 2) < 0.35 * w


def test_gain_lk_follows_tissue_under_a_light_fixed_to_the_image():
    """Under shading fixed to the image a patch that moves changes brightness; plain
    Lucas-Kanade reads that as motion, :func:`gain_lk` (gain and offset per window) does not."""
    from pipeline.sfm.flow import GainLK, gain_lk, grid_corners

    d = np.array([1.3, -0.8])
    a, b, mask = _lit_pair(tuple(d))
    p, _ = grid_corners(a, mask, 8, 1e-6)  # the best corner of every cell: this is about the estimate
    assert len(p) > 200
    truth = p + d.astype(np.float32)
    start = p.copy()  # from zero motion, as a flow without a prior would start
    q, ok = gain_lk(a, b, p, start, GainLK(window_px=15, blur_px=1.5))
    err_gain = np.linalg.norm(q[ok] - truth[ok], axis=1)
    q_lk, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p.reshape(-1, 1, 2), start.reshape(-1, 1, 2), winSize=(15, 15),
                                           maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    err_lk = np.linalg.norm(q_lk.reshape(-1, 2)[st.ravel() > 0] - truth[st.ravel() > 0], axis=1)
    assert ok.mean() > 0.95
    # measured: plain 0.52 px, gain 0.10 px (8-bit levels of a faint texture limit both)
    assert np.median(err_lk) > 0.3  # the premise: the shading drags plain Lucas-Kanade
    assert np.median(err_gain) < 0.15 and np.median(err_gain) < 0.3 * np.median(err_lk)


def test_gain_lk_oracle_recovers_an_exact_gain_and_shift():
    """Brute-force oracle: the same displacement found by an exhaustive search of the window's
    best gain/offset-fitted sub-pixel shift (0.05 px grid) on a texture moved and brightened."""
    from pipeline.sfm.flow import GainLK, gain_lk

    tex = _texture(120, 160, 7).astype(np.float32)
    d = np.array([0.35, -0.6])
    b = 1.25 * cv2.warpAffine(tex, np.float32([[1, 0, d[0]], [0, 1, d[1]]]), (160, 120), flags=cv2.INTER_CUBIC,
                              borderMode=cv2.BORDER_REFLECT) + 12.0
    a8, b8 = np.clip(tex, 0, 255).astype(np.uint8), np.clip(b, 0, 255).astype(np.uint8)
    p = np.array([[60.0, 50.0], [100.0, 70.0]], np.float32)
    q, ok = gain_lk(a8, b8, p, p.copy(), GainLK(window_px=15, blur_px=0.0))
    assert ok.all()
    r = np.arange(-7, 8, dtype=np.float32)
    dx, dy = np.meshgrid(r, r)
    fa, fb = a8.astype(np.float32), b8.astype(np.float32)
    for k in range(len(p)):
        t = cv2.remap(fa, p[k, 0] + dx, p[k, 1] + dy, cv2.INTER_LINEAR).ravel()
        best, arg = np.inf, None
        for sx in np.arange(-1.0, 1.0001, 0.05):
            for sy in np.arange(-1.0, 1.0001, 0.05):
                w = cv2.remap(fb, (p[k, 0] + sx + dx).astype(np.float32), (p[k, 1] + sy + dy).astype(np.float32),
                              cv2.INTER_LINEAR).ravel()
                A = np.stack([t, np.ones_like(t)], 1)
                cost = np.sum((w - A @ np.linalg.lstsq(A, w, rcond=None)[0]) ** 2)
                if cost < best:
                    best, arg = cost, np.array([sx, sy])
        assert np.linalg.norm(q[k] - p[k] - arg) < 0.08  # within the oracle's grid step
        assert np.linalg.norm(q[k] - p[k] - d) < 0.1
