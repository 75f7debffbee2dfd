"""Automatic initialisation: candidate similarities and a batched coarse ICP to rank them.

No clicks: the cloud's robust centre, principal axes and "thickness" (spread across its main
axis, for a tube the lumen radius) are matched against the same statistics of CT surface
neighbourhoods at farthest-point-sampled placements. At each placement the candidates are the
principal-axes alignments (both directions of the main axis, several rolls about it) plus
uniform samples over SO(3); the scale comes from the thickness ratio. All candidates then run
a short trimmed point-to-point similarity ICP together (one tree query per iteration for all
of them) and are ranked by their trimmed residual in cloud units (a collapsed, shrunken fit
does not look good in cloud units).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.register import matching as mt
from pipeline.register import solvers as sv


@dataclass
class Frame:
    """Robust centre, principal axes and spreads of a point set."""

    centre: np.ndarray
    """(3,) centre."""
    axes: np.ndarray
    """(3,3) principal axes as columns, largest spread first, det +1."""
    variances: np.ndarray
    """(3,) variances along the axes (descending)."""

    @property
    def thickness(self) -> float:
        """Spread across the main axis: sqrt(var2 + var3)."""
        return float(np.sqrt(self.variances[1] + self.variances[2]))

    @property
    def half_length(self) -> float:
        """Half extent along the main axis (uniform-distribution estimate sqrt(3 var1))."""
        return float(np.sqrt(3.0 * self.variances[0]))


def principal_frame(points: np.ndarray, keep: float = 0.8, rounds: int = 2) -> Frame:
    """PCA of ``points`` after trimming the ``1 - keep`` largest Mahalanobis distances."""
    P = np.asarray(points, dtype=np.float64)
    sel = P
    for _ in range(rounds + 1):
        c = sel.mean(axis=0)
        C = np.cov((sel - c).T) + np.eye(3) * 1e-12
        if _ == rounds:
            break
        d2 = np.einsum("ij,jk,ik->i", P - c, np.linalg.inv(C), P - c)
        sel = P[d2 <= np.quantile(d2, keep)]
    w, V = np.linalg.eigh(C)
    order = np.argsort(w)[::-1]
    w, V = w[order], V[:, order]
    if np.linalg.det(V) < 0:
        V[:, 2] *= -1
    return Frame(c, V, np.maximum(w, 0.0))


def so3_samples(n: int, seed: int) -> np.ndarray:
    """``n`` rotations (n,3,3): uniform random unit quaternions with a fixed seed."""
    if n <= 0:
        return np.zeros((0, 3, 3))
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _rot_x(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def farthest_point_sample(points: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Indices of ``k`` farthest-point samples (deterministic start at the point nearest the centroid)."""
    P = np.asarray(points)
    k = min(k, len(P))
    start = int(np.argmin(np.sum((P - P.mean(axis=0)) ** 2, axis=1)))
    idx = [start]
    d = np.sum((P - P[start]) ** 2, axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, np.sum((P - P[i]) ** 2, axis=1))
    return np.array(idx)


def candidate_transforms(
    cloud: np.ndarray,
    target: mt.Target,
    *,
    positions: int,
    roll_samples: int,
    so3: int,
    scale_factors: list[float],
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate similarities ``T_ct_from_cloud`` (C,4,4) and their nominal scales (C,)."""
    fc = principal_frame(cloud)
    samples = target.samples
    kd = cKDTree(samples)
    ft_all = principal_frame(samples, keep=1.0, rounds=0)
    picks = samples[farthest_point_sample(samples, positions, seed)]
    # neighbourhood radius of the first thickness estimate: the spacing of the placements
    if len(picks) > 1:
        spacing = float(np.median(cKDTree(picks).query(picks, k=2)[0][:, 1]))
    else:
        spacing = ft_all.half_length
    rho0 = max(spacing, 2.0 * ft_all.thickness / max(positions, 1) ** 0.5, 1e-9)
    rolls = [2 * np.pi * i / max(roll_samples, 1) for i in range(max(roll_samples, 1))]
    flips = [np.eye(3), np.diag([-1.0, 1.0, -1.0])]
    extra = so3_samples(so3, seed)
    Ts, scales = [], []
    for x in picks:
        nb = samples[kd.query_ball_point(x, rho0)]
        if len(nb) < 20:
            continue
        s = principal_frame(nb, keep=1.0, rounds=0).thickness / max(fc.thickness, 1e-300)
        nb = samples[kd.query_ball_point(x, max(s * fc.half_length, rho0))]
        if len(nb) < 20:
            continue
        ft = principal_frame(nb, keep=1.0, rounds=0)
        s0 = ft.thickness / max(fc.thickness, 1e-300)
        rots = [ft.axes @ _rot_x(th) @ D @ fc.axes.T for D in flips for th in rolls]
        rots += list(extra)
        for f in scale_factors:
            s = s0 * f
            for R in rots:
                Ts.append(sv.make_similarity(s, R, ft.centre - s * R @ fc.centre))
                scales.append(s)
    if not Ts:  # degenerate target: fall back to global statistics
        s = ft_all.thickness / max(fc.thickness, 1e-300)
        for R in [ft_all.axes @ D @ fc.axes.T for D in flips] + list(extra):
            Ts.append(sv.make_similarity(s, R, ft_all.centre - s * R @ fc.centre))
            scales.append(s)
    return np.array(Ts), np.array(scales)


def _batched_umeyama(x: np.ndarray, q: np.ndarray, w: np.ndarray, with_scale: bool) -> np.ndarray:
    """Umeyama increments for C candidates at once: x, q (C,n,3), w (C,n) -> (C,4,4)."""
    w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    mx = np.einsum("cn,cnk->ck", w, x)
    mq = np.einsum("cn,cnk->ck", w, q)
    xc = x - mx[:, None]
    qc = q - mq[:, None]
    cov = np.einsum("cn,cni,cnj->cij", w, qc, xc)
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    D = np.ones((len(x), 3))
    D[:, 2] = d
    R = np.einsum("cij,cj,cjk->cik", U, D, Vt)
    var = np.einsum("cn,cn->c", w, np.sum(xc * xc, axis=2))
    s = np.sum(S * D, axis=1) / np.maximum(var, 1e-300) if with_scale else np.ones(len(x))
    T = np.tile(np.eye(4), (len(x), 1, 1))
    T[:, :3, :3] = s[:, None, None] * R
    T[:, :3, 3] = mq - s[:, None] * np.einsum("cij,cj->ci", R, mx)
    return T


def batched_coarse_icp(
    points: np.ndarray,
    target: mt.Target,
    Ts: np.ndarray,
    nominal_scales: np.ndarray,
    *,
    iterations: int,
    trim_fraction: float,
    with_scale: bool,
    scale_range: float = 3.0,
    max_distance: float | None = None,
    threads: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-point similarity ICP of C candidates at once.

    Args:
        points: (n,3) cloud subsample (cloud units).
        Ts: (C,4,4) starting transforms.
        nominal_scales: (C,) scale of each candidate's hypothesis; the scale is kept within
            ``[nominal / scale_range, nominal * scale_range]`` so that no candidate collapses.
        max_distance: matches farther than this (CT mm) are rejected (and the tree search
            stops there, which is what makes far-off candidates cheap); None = unbounded.

    Returns:
        ``(Ts (C,4,4), scores (C,))`` with score = trimmed RMS divided by the scale (cloud units).
    """
    P = np.asarray(points, dtype=np.float64)
    C, n = len(Ts), len(P)
    T = np.array(Ts, dtype=np.float64)
    hints = None
    lo, hi = nominal_scales / scale_range, nominal_scales * scale_range
    k = max(3, int(n * trim_fraction))
    bound = np.inf if max_distance is None else float(max_distance)
    for it in range(iterations + 1):
        X = np.einsum("cij,nj->cni", T[:, :3, :3], P) + T[:, None, :3, 3]
        r = target.tree.closest_points(X.reshape(-1, 3), hint_faces=hints, max_distance=bound, threads=threads or None)
        hints = np.asarray(r.faces, dtype=np.int64)
        D = np.asarray(r.distances).reshape(C, n)
        found = np.isfinite(D)
        D = np.where(found, D, bound)
        Q = np.where(found[..., None], np.asarray(r.points).reshape(C, n, 3), X)
        part = np.partition(D, k - 1, axis=1)
        thr = part[:, k - 1]
        if it == iterations:
            scale = np.cbrt(np.linalg.det(T[:, :3, :3]))
            scores = np.sqrt(np.mean(part[:, :k] ** 2, axis=1)) / scale
            return T, scores
        W = ((D <= thr[:, None]) & found).astype(np.float64)
        starved = W.sum(axis=1) < 6
        W[starved] = 1.0  # Q = X there: the increment is the identity
        dT = _batched_umeyama(X, Q, W, with_scale)
        T = dT @ T
        scale = np.cbrt(np.linalg.det(T[:, :3, :3]))
        bad = (scale < lo) | (scale > hi) | ~np.isfinite(scale)
        if bad.any():
            cl = np.clip(np.nan_to_num(scale, nan=1.0), lo, hi)
            f = (cl / np.where(np.isfinite(scale) & (scale > 0), scale, 1.0))[bad]
            cen = P.mean(axis=0)
            moved = np.einsum("cij,j->ci", T[bad, :3, :3], cen) + T[bad, :3, 3]
            T[bad, :3, :3] *= f[:, None, None]
            T[bad, :3, 3] = moved - np.einsum("cij,j->ci", T[bad, :3, :3], cen)
    raise AssertionError("unreachable")


def distinct(T_a: np.ndarray, T_b: np.ndarray, points: np.ndarray, tol_mm: float) -> bool:
    """True when the two transforms place ``points`` more than ``tol_mm`` apart (RMS)."""
    d = sv.apply(T_a, points) - sv.apply(T_b, points)
    return bool(np.sqrt(np.mean(np.sum(d * d, axis=1))) > tol_mm)
