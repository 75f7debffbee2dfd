"""Global search of the similarity ``T_ct_from_cloud`` (the first of search / refine / assess).

With camera centres (:func:`camera_search`): a hypothesis puts the cloud's camera centroid
``c0`` at an interior position ``x`` of the CT lumen and turns the cloud by ``R``; every cloud
point ``p`` then lies on the ray from ``x`` along ``R (p - c0)``, and because a reconstructed
point is the first wall its camera's ray meets, the scale that puts ``p`` on the CT wall is
``depth_CT(x, R d) / |p - c0|``. One scale must serve all points: the hypothesis' score is the
number of sampled rays whose scale agrees with their median, which also fixes the scale
(no scale sampling). Depths come from per-position cube-map tables
(:class:`~pipeline.register.freespace.LumenTable`), so millions of hypotheses are scored per
second; the best few thousand are re-scored with exact ray casts and more rays, the best
hundred with closest-point distances of the whole transform and the camera path's free
space (without a prior the table's best hypothesis at each of a few hundred positions also
goes there unclimbed: ``search_verify_table``), and the best distinct ones go to the
refinement.

Without camera centres (:func:`bare_search`): the older principal-axes candidates and a
batched coarse ICP (:mod:`pipeline.register.init`).

A prior (:class:`Prior`) restricts either search to a neighbourhood of a given transform.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.register import init as ini
from pipeline.register import solvers as sv
from pipeline.register.freespace import FreeSpace, cube_index


@dataclass
class Prior:
    """A rough pose and how far the truth may be from it."""

    T_ct_from_cloud: np.ndarray
    """4x4 similarity cloud -> CT mm."""
    tolerance_mm: float = 15.0
    """Largest distance (CT mm) of the true camera centroid (or cloud centroid without cameras) from the prior's."""
    tolerance_deg: float = 30.0
    """Largest rotation angle between the true and the prior rotation."""
    tolerance_scale: float = 2.0
    """Largest factor between the true and the prior scale."""

    @property
    def scale(self) -> float:
        return float(np.cbrt(np.linalg.det(self.T_ct_from_cloud[:3, :3])))

    @property
    def rotation(self) -> np.ndarray:
        return self.T_ct_from_cloud[:3, :3] / self.scale


@dataclass
class Hypothesis:
    """A start of the refinement."""

    T_ct_from_cloud: np.ndarray
    score: float
    """Search score (higher is better): fraction of points within the match tolerance."""


@dataclass
class SearchResult:
    hypotheses: list[Hypothesis]
    """Distinct starts, best first."""
    evaluated: int
    """Hypotheses scored."""
    timings: dict = field(default_factory=dict)
    """Wall seconds: 'table' (lumen table, once per mesh), 'score' (cube-map scoring),
    'rays' (exact re-scoring), 'verify' (closest points + free space)."""


def fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], -1)


def _frame(w: np.ndarray) -> np.ndarray:
    """(K,3,3) right-handed frames with first column ``w`` (K,3)."""
    a = np.where(np.abs(w[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    b = np.cross(w, a)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    c = np.cross(w, b)
    return np.stack([w, b, c], -1)


def _rot_axis(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(K,3,3) rotations about unit axes (K,3) by angles (K,)."""
    K = np.zeros((len(axis), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def rotation_samples(view_dir_cloud: np.ndarray, n_directions: int, n_rolls: int) -> np.ndarray:
    """(n_directions * n_rolls, 3, 3) rotations cloud -> CT: the cloud's mean viewing direction
    sent to each of ``n_directions`` Fibonacci directions, with ``n_rolls`` rolls about it."""
    W = fibonacci_sphere(n_directions)
    Fc = _frame(view_dir_cloud[None])[0]
    Fw = _frame(W)
    rolls = 2 * np.pi * np.arange(n_rolls) / n_rolls
    Rr = np.stack([np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]]) for r in rolls])
    R = np.einsum("wij,rjk,lk->wril", Fw, Rr, Fc).reshape(-1, 3, 3)
    return R


def local_rotations(R0: np.ndarray, max_deg: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rotations within ``max_deg`` of ``R0`` (uniform in the ball of rotation vectors), R0 first."""
    ax = rng.normal(size=(n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ang = np.deg2rad(max_deg) * rng.random(n) ** (1 / 3)
    R = _rot_axis(ax, ang) @ R0
    return np.concatenate([R0[None], R[:-1]])


def _spread_subset(dirs: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` directions spread over the view (farthest-point sampling)."""
    return ini.farthest_point_sample(dirs, min(k, len(dirs)))


def supported(points: np.ndarray, k: int = 10, factor: float = 2.0) -> np.ndarray:
    """(N,) True for points on a densely sampled surface: the distance to the ``k``-th neighbour
    at most ``factor`` x its median. Isolated points (MVS floaters, outliers) fail. The ray
    subsets are drawn from these: farthest-point sampling of directions otherwise prefers
    outliers, whose directions are the unusual ones."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64)
    if len(P) <= 4 * k:
        return np.ones(len(P), bool)
    dk = cKDTree(P).query(P, k=k + 1)[0][:, -1]
    keep = dk <= factor * np.median(dk)
    return keep if keep.sum() >= 4 * k else np.ones(len(P), bool)


def interior(points: np.ndarray, max_shift: float, k: int = 32, rings: int = 2) -> np.ndarray:
    """(N,) True for points away from the cloud's edge: the centroid of a point's ``k``
    neighbours lies within ``max_shift`` x their mean distance of it, along the surface (at an
    edge the neighbours all lie to one side: about 0.6), and no point within ``rings - 1``
    neighbour rings of it is an edge point. The ray subsets are drawn from these. Their
    farthest-point sampling of directions otherwise picks the view's rim, and a ray along the
    rim's deformed or noisy direction slips past the end of an open CT patch or grazes the wall
    that bounds the view: it finds no wall, or a different one, even at the true pose (on the
    nasal patches up to 5 of 12 rays). ``max_shift`` <= 0: every point."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64)
    if max_shift <= 0 or len(P) <= 4 * k:
        return np.ones(len(P), bool)
    dist, nb = cKDTree(P).query(P, k=k + 1)
    Q = P[nb[:, 1:]]
    centroid = Q.mean(axis=1)
    off = centroid - P
    # in the tangent plane only: noise along the normal offsets the centroid anywhere
    X = Q - centroid[:, None]
    normal = np.linalg.eigh(np.einsum("nki,nkj->nij", X, X))[1][:, :, 0]
    off -= np.einsum("ni,ni->n", off, normal)[:, None] * normal
    shift = np.linalg.norm(off, axis=1) / np.maximum(dist[:, 1:].mean(axis=1), 1e-300)
    edge = shift > max_shift
    for _ in range(rings - 1):
        edge = edge | edge[nb[:, 1:9]].any(axis=1)
    return ~edge


def _robust_scale(log_ratio: np.ndarray, weight: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median of the log scales along the last axis, the count of rays within ``tol`` of it
    and the mean clipped deviation (tie-break). A ray's deviation is weighted by its length
    over the median length (``weight``): the tolerance is a fraction of the view's depth, not of
    each ray's (a 0.3 mm deformation is 6 % of a 5 mm ray)."""
    med = np.median(log_ratio, axis=-1)
    dev = np.abs(log_ratio - med[..., None]) * weight
    return med, (dev < tol).sum(-1), np.minimum(dev, tol).mean(-1)


def _similarity(x: np.ndarray, s: np.ndarray, R: np.ndarray, c0: np.ndarray) -> np.ndarray:
    """(K,4,4) transforms p -> x + s R (p - c0)."""
    T = np.tile(np.eye(4), (len(s), 1, 1))
    T[:, :3, :3] = s[:, None, None] * R
    T[:, :3, 3] = x - s[:, None] * np.einsum("kij,j->ki", R, c0)
    return T


def camera_search(points: np.ndarray, cameras: np.ndarray, target, space: FreeSpace, cfg, *,
                  prior: Prior | None = None, threads: int | None = None, seed: int = 0,
                  debug: dict | None = None) -> SearchResult:
    """Global (or prior-restricted) search using the camera centres (see the module docstring).

    Args:
        points: (N,3) cloud (its units).
        cameras: (K,3) camera centres in the cloud's frame.
        target: :class:`~pipeline.register.matching.Target` of the CT mesh.
        space: :class:`FreeSpace` of the same mesh.
        cfg: :class:`~pipeline.register.config.RegisterConfig` (the ``search_*`` fields).
        prior: restricts positions, rotations and scales to its tolerance.
        debug: when a dict, receives the batched-ICP poses and scores (diagnostics, tests).

    Returns:
        :class:`SearchResult` with up to ``cfg.search_starts`` (``cfg.prior_starts`` +
        ``cfg.prior_retry_starts`` with a prior) distinct hypotheses.
    """
    rng = np.random.default_rng(seed)
    timings: dict[str, float] = {}
    C = np.asarray(cameras, np.float64).reshape(-1, 3)
    rays = _Rays.from_cloud(points, C)

    t0 = time.perf_counter()
    table = space.lumen_table(target.tree, n=cfg.search_cube_cells, max_positions=cfg.search_positions)
    timings["table"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    R, pos, log_s = _search_space(table, rays, cfg, prior, rng)
    sup = supported(rays.P)
    inner = sup.copy()
    inner[sup] = interior(rays.P[sup], cfg.search_rim_shift)
    sup = np.flatnonzero(inner if inner.sum() >= 40 else sup)  # a view with almost no inside keeps its rim
    best_key = _score_table(table, rays, sup, R, pos, log_s, cfg)
    evaluated = len(pos) * len(R)
    timings["score"] = time.perf_counter() - t0
    if len(best_key) == 0:
        return SearchResult([], evaluated, timings)

    t0 = time.perf_counter()
    Xk, Rk = table.positions[best_key[:, 0]], R[best_key[:, 1]]
    Xh, Rh, med, score2, med_kept, score_kept = _climb(table, space, rays, sup, Xk, Rk, log_s, cfg, rng)
    n_verify, n_starts = ((cfg.search_verify, cfg.search_starts) if prior is None
                          else (cfg.prior_verify, cfg.prior_starts + cfg.prior_retry_starts))
    order = np.argsort(-score2)[:n_verify]
    order = order[np.isfinite(score2[order])]
    Ts = _similarity(Xh[order], np.exp(med[order]), Rh[order], rays.c0)
    if cfg.search_verify_table > 0 and prior is None:  # with a prior: unmeasured, so left out
        j = best_per_position(best_key[:, 0], cfg.search_verify_table)
        j = j[np.isfinite(score_kept[j])]
        Ts = np.concatenate([Ts, _similarity(Xk[j], np.exp(med_kept[j]), Rk[j], rays.c0)])
    timings["rays"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    Ts, score3, rms_cloud, size_mm = _verify(rays.P, C, Ts, target, space, log_s, cfg, rng, threads)
    o3 = np.argsort(-score3)
    if debug is not None:
        debug.update(Ts=Ts[o3], score=score3[o3], rms=rms_cloud[o3], stage2=(Xh, Rh, med, score2))
    timings["verify"] = time.perf_counter() - t0
    return SearchResult(_distinct_hypotheses(rays.P, Ts, score3, o3, size_mm, cfg, n_starts), evaluated, timings)


@dataclass
class _Rays:
    """The cloud as rays from the cameras' mean centre ``c0``: unit directions ``d`` and lengths
    ``L`` of the points ``P`` (those off ``c0``), in the cloud's units."""

    P: np.ndarray
    d: np.ndarray
    L: np.ndarray
    c0: np.ndarray
    view: np.ndarray
    """Mean viewing direction (unit)."""

    @classmethod
    def from_cloud(cls, points: np.ndarray, cameras: np.ndarray) -> "_Rays":
        P = np.asarray(points, np.float64)
        c0 = cameras.mean(axis=0)
        v = P - c0
        L = np.linalg.norm(v, axis=1)
        ok = L > 1e-9 * max(float(L.max()), 1e-300)
        P, v, L = P[ok], v[ok], L[ok]
        d = v / L[:, None]
        view = d.mean(axis=0)
        return cls(P, d, L, c0, view / (np.linalg.norm(view) or 1.0))


def _search_space(table, rays: _Rays, cfg, prior: Prior | None, rng: np.random.Generator):
    """(rotations (R,3,3), indices of the table positions searched, (log scale lo, hi)): the whole
    lumen, every viewing direction and roll and the configured scales, or the prior's tolerance."""
    if prior is None:
        R = rotation_samples(rays.view, cfg.search_directions, cfg.search_rolls)
        return R, np.arange(len(table.positions)), (np.log(cfg.min_scale), np.log(cfg.max_scale))
    R = local_rotations(prior.rotation, prior.tolerance_deg, cfg.prior_rotations, rng)
    x_prior = sv.apply(prior.T_ct_from_cloud, rays.c0[None])[0]
    pos = np.flatnonzero(np.linalg.norm(table.positions - x_prior, axis=1) <= prior.tolerance_mm + 0.5 * table.spacing_mm)
    return R, pos, (np.log(prior.scale / prior.tolerance_scale), np.log(prior.scale * prior.tolerance_scale))


def table_scores_numpy(log_depth: np.ndarray, jj: np.ndarray, cells: np.ndarray, log_length: np.ndarray,
                       weight: np.ndarray, tol: float, log_s) -> np.ndarray:
    """(J, R) scores of positions ``jj`` under the rotations whose rays fall in cube-map
    ``cells`` (R, M): the number of rays whose log scale is within ``tol`` of their median,
    less the mean clipped deviation over ``tol``; -inf where the median scale is outside
    ``log_s``. The oracle of the C++ kernel the search runs (``_core.ray_table_scores``)."""
    lr = log_depth[jj][:, cells] - log_length  # (J, R, M) log scale of each ray
    med, cnt, dev = _robust_scale(lr, weight, tol)
    return np.where((med >= log_s[0]) & (med <= log_s[1]), cnt - dev / tol, -np.inf)


def table_top_numpy(scores: np.ndarray, keep: int) -> tuple[np.ndarray, np.ndarray]:
    """(flat indices, scores) of the ``keep`` best finite entries of ``scores`` (J, R), by score
    descending, then flat index ascending (a strict order: no tie is left to chance). The oracle
    of the C++ selection the search runs (``_core.ray_table_top``)."""
    flat = np.asarray(scores, np.float64).ravel()
    idx = np.flatnonzero(np.isfinite(flat))
    order = np.lexsort((idx, -flat[idx]))[:keep]
    return idx[order], flat[idx[order]]


def _score_table(table, rays: _Rays, sup: np.ndarray, R: np.ndarray, pos: np.ndarray, log_s, cfg, *,
                 kernel: bool = True) -> np.ndarray:
    """(K,2) (position index, rotation index) of the ``cfg.search_keep`` best hypotheses by the
    table's depths along ``cfg.search_rays`` rays (robust agreement of their log scales), best
    first. ``kernel=False`` scores with :func:`table_scores_numpy` and selects with
    :func:`table_top_numpy` (the oracles: the same keys in the same order, many times slower
    and with the whole (positions, rotations) array in memory)."""
    from pipeline.spatial import _core

    log_depth = table.log_depth
    sub1 = sup[_spread_subset(rays.d[sup], cfg.search_rays)]
    idx1 = np.ascontiguousarray(cube_index(np.einsum("rij,mj->rmi", R, rays.d[sub1]), table.n), np.int64)
    logL1 = np.log(rays.L[sub1])
    w1 = rays.L[sub1] / np.median(rays.L[sub1])
    jj = np.ascontiguousarray(pos, np.int64)
    if kernel:
        flat, _ = _core.ray_table_top(log_depth, jj, idx1, logL1, w1, float(cfg.search_log_tolerance),
                                      float(log_s[0]), float(log_s[1]), int(cfg.search_keep), int(cfg.threads))
    else:  # in chunks of positions: the (J, R, M) gather of all at once would not fit in memory
        chunk = max(1, int(3_000_000 // max(idx1.size, 1)))
        scores = np.concatenate([np.zeros((0, len(R)))] + [
            table_scores_numpy(log_depth, jj[a:a + chunk], idx1, logL1, w1, cfg.search_log_tolerance, log_s)
            for a in range(0, len(jj), chunk)])
        flat, _ = table_top_numpy(scores, cfg.search_keep)
    return np.stack([jj[flat // len(R)], flat % len(R)], -1)


def best_per_position(position_keys: np.ndarray, n: int) -> np.ndarray:
    """Indices of the first (best-ranked) hypothesis of each distinct table position in
    ``position_keys`` (ranked best first), in rank order, at most ``n``."""
    _, first = np.unique(np.asarray(position_keys), return_index=True)
    return np.sort(first)[:n]


def _climb(table, space: FreeSpace, rays: _Rays, sup: np.ndarray, Xh: np.ndarray, Rh: np.ndarray, log_s, cfg,
           rng: np.random.Generator):
    """Exact rays (cast through the CT, ``cfg.search_rays_fine`` of them) from the table's best
    hypotheses, then hill climbing off the grid: the table's positions and rotations are a few
    mm and degrees apart, which is more than thin views tolerate. Returns (positions,
    rotations, log scales, scores) of the ``cfg.search_climb`` best, then the exact rays' log
    scales and scores of every hypothesis given (in their order)."""
    d, L = rays.d, rays.L
    sub2 = sup[_spread_subset(d[sup], cfg.search_rays_fine)]
    w2 = L[sub2] / np.median(L[sub2])

    def exact(Xq, Rq):
        e2 = np.einsum("hij,mj->hmi", Rq, d[sub2])
        depth = space.cast(np.repeat(Xq[:, None], len(sub2), 1), e2)
        lr = np.log(np.where(np.isfinite(depth), depth, 1e4)) - np.log(L[sub2])
        m, c, dv = _robust_scale(lr, w2, cfg.search_log_tolerance)
        return m, np.where((m >= log_s[0]) & (m <= log_s[1]), c - dv / cfg.search_log_tolerance, -np.inf)

    med_kept, score_kept = exact(Xh, Rh)
    top = np.argsort(-score_kept)[: cfg.search_climb]
    Xh, Rh, med, score2 = Xh[top], Rh[top], med_kept[top], score_kept[top]
    for rnd in range(cfg.search_climb_rounds):
        shrink = 0.6 ** rnd
        Xq = Xh + rng.normal(scale=table.spacing_mm / 3 * shrink, size=Xh.shape)
        ax = rng.normal(size=(len(Rh), 3))
        ax /= np.linalg.norm(ax, axis=1, keepdims=True)
        Rq = _rot_axis(ax, np.deg2rad(rng.normal(scale=4.0 * shrink, size=len(Rh)))) @ Rh
        mq, sq = exact(Xq, Rq)
        better = sq > score2
        Xh[better], Rh[better], med[better], score2[better] = Xq[better], Rq[better], mq[better], sq[better]
    return Xh, Rh, med, score2, med_kept, score_kept


def _verify(P: np.ndarray, C: np.ndarray, Ts: np.ndarray, target, space: FreeSpace, log_s, cfg,
            rng: np.random.Generator, threads: int | None):
    """Local refinement of the whole transforms together (a short trimmed ICP corrects the
    grid's position and rotation steps), then the camera path's free space: each camera in the
    air of the lumen (:meth:`FreeSpace.in_lumen`), the path between them free. Returns (poses,
    scores (-inf where the free space or the scale fails), cloud RMS, cloud size in mm per pose)."""
    sub3 = rng.choice(len(P), size=min(len(P), cfg.search_verify_points), replace=False)
    s_h = np.cbrt(np.linalg.det(Ts[:, :3, :3]))
    Ts, rms_cloud = ini.batched_coarse_icp(P[sub3], target, Ts, s_h, iterations=cfg.search_icp_iterations,
                                           trim_fraction=cfg.trim_fraction, with_scale=cfg.estimate_scale,
                                           scale_range=1.5, threads=threads)
    s_h = np.cbrt(np.linalg.det(Ts[:, :3, :3]))
    size_cloud = float(np.sqrt(np.mean(np.sum((P - P.mean(axis=0)) ** 2, axis=1))))
    cams = np.einsum("kij,nj->kni", Ts[:, :3, :3], C) + Ts[:, None, :3, 3]
    free = np.ones(len(Ts), bool)
    if len(C) > 1:
        free &= ~space.blocked(cams[:, :-1].reshape(-1, 3), cams[:, 1:].reshape(-1, 3), 0.0).reshape(len(Ts), -1).any(axis=1)
    inside = space.in_lumen(cams.reshape(-1, 3)).reshape(len(Ts), -1).mean(axis=1) >= cfg.lumen_min_camera_fraction
    ok_s = (s_h >= np.exp(log_s[0])) & (s_h <= np.exp(log_s[1]))
    score3 = np.where(free & inside & ok_s, -rms_cloud / size_cloud, -np.inf)
    return Ts, score3, rms_cloud, s_h * size_cloud


def _distinct_hypotheses(P: np.ndarray, Ts: np.ndarray, score3: np.ndarray, order: np.ndarray, size_mm: np.ndarray,
                         cfg, n_starts: int) -> list[Hypothesis]:
    """Up to ``n_starts`` of the verified poses, best first, each farther than
    ``cfg.search_distinct_fraction`` of the cloud's size from those before it."""
    hyps: list[Hypothesis] = []
    ref = P[ini.farthest_point_sample(P, 64)]
    for i in order:
        if not np.isfinite(score3[i]):
            break
        if all(ini.distinct(Ts[i], h.T_ct_from_cloud, ref, cfg.search_distinct_fraction * size_mm[i]) for h in hyps):
            hyps.append(Hypothesis(Ts[i], float(score3[i])))
        if len(hyps) >= n_starts:
            break
    return hyps


def bare_search(points: np.ndarray, target, cfg, *, prior: Prior | None = None, threads: int | None = None,
                seed: int = 0) -> SearchResult:
    """Search without camera centres: principal-axes candidates and a batched coarse ICP
    (or, with a prior, perturbations of the prior within its tolerance), best distinct first."""
    rng = np.random.default_rng(seed)
    P = np.asarray(points, np.float64)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    idx_c = rng.choice(len(P), size=min(len(P), cfg.coarse_points), replace=False)
    if prior is None:
        Ts, s_nom = ini.candidate_transforms(
            P[idx_c], target, positions=cfg.positions, roll_samples=cfg.roll_samples,
            so3=cfg.so3_samples, scale_factors=list(cfg.scale_factors), seed=seed,
        )
    else:
        n = cfg.prior_rotations
        Rs = local_rotations(prior.rotation, prior.tolerance_deg, n, rng)
        c = P.mean(axis=0)
        x0 = sv.apply(prior.T_ct_from_cloud, c[None])[0]
        off = rng.normal(size=(n, 3))
        off *= (prior.tolerance_mm * rng.random(n) ** (1 / 3) / np.linalg.norm(off, axis=1))[:, None]
        off[0] = 0
        sc = prior.scale * np.exp(rng.uniform(-1, 1, n) * np.log(prior.tolerance_scale))
        sc[0] = prior.scale
        Ts = _similarity(x0 + off, sc, Rs, c)
        s_nom = sc
    fc = ini.principal_frame(P[idx_c])
    bound = float(np.max(s_nom) * fc.thickness)
    Ts, scores = ini.batched_coarse_icp(
        P[idx_c], target, Ts, s_nom, iterations=cfg.coarse_iterations, trim_fraction=cfg.trim_fraction,
        with_scale=cfg.estimate_scale, threads=threads, max_distance=bound,
    )
    if prior is not None:  # stay within the prior's tolerance
        s = np.cbrt(np.linalg.det(Ts[:, :3, :3]))
        inside = (s >= prior.scale / prior.tolerance_scale) & (s <= prior.scale * prior.tolerance_scale)
        scores = np.where(inside, scores, np.inf)
    order = np.argsort(scores)[: cfg.coarse_keep]
    idx_c2 = rng.choice(len(P), size=min(len(P), cfg.coarse2_points), replace=False)
    Ts, scores = ini.batched_coarse_icp(
        P[idx_c2], target, Ts[order], s_nom[order], iterations=cfg.coarse2_iterations,
        trim_fraction=cfg.trim_fraction, with_scale=cfg.estimate_scale, threads=threads, max_distance=bound,
    )
    timings["score"] = time.perf_counter() - t0
    ref = P[ini.farthest_point_sample(P, 64)]
    radius = float(np.sqrt(np.mean(np.sum((P - P.mean(axis=0)) ** 2, axis=1))))
    hyps: list[Hypothesis] = []
    for i in np.argsort(scores):
        if not np.isfinite(scores[i]):
            break
        s_i = float(np.cbrt(np.linalg.det(Ts[i][:3, :3])))
        if all(ini.distinct(Ts[i], h.T_ct_from_cloud, ref, 0.05 * radius * s_i) for h in hyps):
            hyps.append(Hypothesis(Ts[i], -float(scores[i])))
        if len(hyps) >= cfg.refine_candidates:
            break
    return SearchResult(hyps, len(order), timings)
