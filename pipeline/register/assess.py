"""The verdict on a pose (the last of search / refine / assess): checks a wrong pose cannot pass.

* **Residuals against the cloud's own noise.** The noise a cloud carries is measured on the
  cloud itself (the spread of each point about the plane of its neighbours, converted to mm
  with the pose's scale), plus an allowance for smooth deformation (tissue motion, MVS bias)
  the cloud cannot see. Inliers are the points within ``assess_inlier_sigmas`` of that; too
  few inliers, or an inlier RMS or median above what noise of the expected RMS gives, fail.
* **Free space.** With camera centres: every camera must be in the air of the lumen (most
  walls it sees face it with their air side, :meth:`FreeSpace.in_lumen`), the
  path between consecutive cameras free, and the inliers visible, i.e. for each a camera
  whose ray reaches it without crossing a wall first.
* **A margin against the best distinct alternative** of the search (a pose more than
  ``assess_distinct_mm`` away, RMS over the cloud, in a minimum of its own: a barrier of the fit
  lies between them, :func:`on_the_flank`): its fit score (inlier fraction x visible fraction)
  must be at least ``min_margin`` lower. Nothing later resets this.
* **A minimum of the fit.** A refinement from the pose must leave it where it is (within
  ``assess_stationary_mm``): residuals can look right on a pose a degree or two off.
* **Observability.** The smallest/largest eigenvalue of the normalised 7x7 point-to-plane
  information matrix of the inliers on their CT faces; below ``min_eig_ratio`` the view
  cannot fix the pose (e.g. it slides along a straight lumen) and the result is flagged.
* **Predicted error.** The displacement that a smooth deformation could cause along the weakest
  direction; the deformation assumed is an upper bound of what the smooth part of the residuals
  shows, given the part the pose absorbs (:func:`deformation_estimate_mm`), between a floor and
  half the allowance. Above
  ``assess_max_predicted_error_mm`` the result is flagged as weakly observable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from pipeline.register import solvers as sv

_MODES = ("rotates about x", "rotates about y", "rotates about z", "slides along x", "slides along y",
          "slides along z", "scale")


def cloud_noise(points: np.ndarray, k: int = 12, max_points: int = 3000, seed: int = 0) -> float:
    """Noise of a cloud in its own units: median over points of the RMS distance of the ``k``
    nearest neighbours to their best plane (corrected for the plane's 3 fitted parameters)."""
    P = np.asarray(points, np.float64)
    if len(P) <= k:
        return 0.0
    rng = np.random.default_rng(seed)
    q = P[rng.choice(len(P), size=min(len(P), max_points), replace=False)]
    _, nb = cKDTree(P).query(q, k=k)
    X = P[nb] - P[nb].mean(axis=1, keepdims=True)
    lam = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", X, X) / k)[:, 0]
    return float(np.sqrt(np.median(np.maximum(lam, 0.0)) * k / (k - 3)))


def information_matrix(points_mm: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(7x7 point-to-plane information matrix per point, centroid, RMS radius): parameters
    rotation (rad), translation / radius and log-scale about the centroid, so that every
    parameter moves the points by about its value times the RMS radius."""
    J, c, r = _jacobian(points_mm, normals)
    return J.T @ J / max(len(J), 1), c, r


def information_jacobian(points_mm: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,7) point-to-plane Jacobian of :func:`information_matrix` (its rows' outer products
    sum to N x that matrix)."""
    return _jacobian(points_mm, normals)[0]


def _jacobian(points_mm: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    P = np.asarray(points_mm, float)
    n = np.asarray(normals, float)
    c = P.mean(axis=0)
    r = float(np.sqrt(np.mean(np.sum((P - c) ** 2, axis=1)))) or 1.0
    x = (P - c) / r
    return np.hstack([np.cross(x, n), n, np.einsum("ij,ij->i", n, x)[:, None]]), c, r


def information_eig_ratio(points_mm: np.ndarray, normals: np.ndarray) -> tuple[float, np.ndarray]:
    """(lambda_min / lambda_max, weakest eigenvector) of the 7x7 point-to-plane information
    matrix: rotation, translation, scale about the centroid, coordinates in RMS radii."""
    w, E = np.linalg.eigh(information_matrix(points_mm, normals)[0])
    return float(max(w[0], 0.0) / max(w[-1], 1e-300)), E[:, 0]


def predicted_error_mm(points_mm: np.ndarray, normals: np.ndarray, deformation_mm: float, correlation_mm: float) -> float:
    """Expected RMS displacement (mm) of the points that a smooth normal deformation of RMS
    ``deformation_mm`` and correlation length ``correlation_mm`` causes along the weakest
    direction of the fit: deformation / sqrt(lambda_min) / sqrt(independent patches), with
    lambda_min the smallest eigenvalue of the per-point information matrix in mm units."""
    M, _, r = information_matrix(points_mm, normals)  # parameters in mm of displacement at the RMS radius
    lam = float(max(np.linalg.eigvalsh(M)[0], 1e-12))
    patches = max(1.0, np.pi * r * r / (correlation_mm * correlation_mm))
    return float(deformation_mm / np.sqrt(lam) / np.sqrt(patches))


def deformation_estimate_mm(inliers_mm: np.ndarray, normals: np.ndarray, residuals_mm: np.ndarray, noise_mm: float,
                            cfg, *, max_points: int = 800, max_disc_points: int = 50_000) -> float:
    """RMS smooth deformation (mm) the predictor assumes for a pose: a one-sided upper bound of
    what the residuals show, kept within [``assess_deformation_min_mm``, ``assess_deformation_mm`` / 2]
    unless the residuals' own estimate (the smooth energy they show over tr(M)) is larger, which
    is then kept.

    Model: the deformation is a random field along the normals with a Gaussian covariance of
    correlation length L = ``assess_deformation_correlation_mm`` and RMS sigma; the pose absorbs
    the part of it in the span of the 7 point-to-plane Jacobian columns, the rest stays in the
    residual. The smooth part of the residual is measured by the mean of the signed residuals
    (cut at 3 robust sigmas: outliers near a wall) over discs of radius L/4, less the white
    variance that each mean keeps (the residuals' own variance in the disc over their count),
    plus twice that part's own spread;
    its energy is sigma^2 x tr(M), with
    M = (I - P) K (I - P) on up to ``max_points`` inliers. sigma^2 gets the upper bound at
    ``assess_deformation_confidence`` from a chi-square of tr(M)^2 / tr(M^2) degrees of freedom
    (how many independent patches the residual sees). A view the pose absorbs almost wholly
    (a few patches across) has few degrees of freedom and a wide bound: its residual says little.
    A wrong pose shows its misfit as residual and gets the full allowance."""
    from scipy.stats import chi2

    hi = cfg.assess_deformation_mm / 2
    lo = min(cfg.assess_deformation_min_mm, hi)
    P = np.asarray(inliers_mm, np.float64)
    if len(P) < 16:
        return hi
    res = np.asarray(residuals_mm, np.float64)
    nrm = np.asarray(normals, np.float64)
    # outliers that fell near a wall (within the inlier threshold) are not deformation: a cut at
    # 3 robust sigmas of the residuals keeps the surface and any smooth field that spreads them
    mid = float(np.median(res))
    spread_r = 1.4826 * float(np.median(np.abs(res - mid)))
    if spread_r > 0:
        keep = np.abs(res - mid) <= 3.0 * spread_r
        if keep.sum() >= 16:
            P, res, nrm = P[keep], res[keep], nrm[keep]
    if len(P) > max_disc_points:  # the discs' averages need density, not every point of a dense cloud
        keep = np.linspace(0, len(P) - 1, max_disc_points).astype(np.int64)
        P, res, nrm = P[keep], res[keep], nrm[keep]
    L = cfg.assess_deformation_correlation_mm
    k = np.linspace(0, len(P) - 1, min(max_points, len(P))).astype(np.int64)
    discs = cKDTree(P).query_ball_point(P[k], L / 4)
    count = np.array([len(b) for b in discs], np.float64)
    # each disc's mean and the white part it keeps: the residuals' own variance in the disc over
    # their count (the noise level stated for the cloud is not needed, nor trusted)
    smooth = np.array([res[b].mean() for b in discs])
    white = np.array([res[b].var(ddof=1) if len(b) > 1 else noise_mm ** 2 for b in discs])
    noise_part = float(np.sum(white / count))
    # the noise part has a spread of its own (~ sqrt(2 / independent discs) of it): two of
    # those are added, so that a residual at the noise on a view of few discs bounds nothing
    spread = np.sqrt(2.0 / max(1.0, len(P) / float(count.mean()))) * noise_part
    shown = max(float(np.sum(smooth ** 2)) - noise_part, 0.0)  # the smooth energy the residuals show
    energy = shown + 2.0 * spread
    Q = np.linalg.qr(information_jacobian(P[k], nrm[k]))[0]
    K = np.exp(-np.sum((P[k, None] - P[None, k]) ** 2, axis=2) / (2 * L * L))
    IPK = K - Q @ (Q.T @ K)
    M = IPK - (IPK @ Q) @ Q.T
    trM, trM2 = float(np.trace(M)), float(np.sum(M * M))
    if trM <= 1e-9 * len(k) or trM2 <= 0:
        return hi
    dof = trM * trM / trM2
    sigma2 = energy / (trM2 / trM * chi2.ppf(1.0 - cfg.assess_deformation_confidence, dof))
    # the allowance caps the upper bound (a view of few patches bounds little), never what the
    # residuals show outright: a cloud distorted beyond the allowance (a drifting SfM, biased
    # depths) keeps its own estimate, else a pose it pulled along the weak direction would pass
    return float(np.clip(np.sqrt(sigma2), lo, max(hi, np.sqrt(shown / trM))))


def weakest_mode(vec: np.ndarray, axis_mm: np.ndarray | None = None) -> str:
    """Words for the weakest eigenvector: 'slides along the lumen', 'rolls about ...', ..."""
    rot, tr, sc = np.linalg.norm(vec[:3]), np.linalg.norm(vec[3:6]), abs(vec[6])
    kind = int(np.argmax([rot, tr, sc]))
    if kind == 1:
        return "slides along the lumen"
    if kind == 0:
        return "rolls about the lumen axis"
    return "its scale is not determined"


@dataclass
class Assessment:
    """The verdict on one pose."""

    success: bool
    confidence: float
    """0..1; 0 when a check failed (success rate per confidence bin: benchmarks/register.md)."""
    failure_reason: str
    """Empty on success; otherwise the failed checks, '; '-separated."""
    fit_score: float
    """Inlier fraction x visible fraction (what the margin compares)."""
    inlier_fraction: float
    inlier_threshold_mm: float
    rms_mm: float
    """RMS distance of the inliers to the CT (mm)."""
    expected_rms_mm: float
    """RMS the inliers should have: sqrt(noise^2 + deformation allowance^2)."""
    cloud_noise_mm: float
    """The cloud's own noise (mm at this pose's scale)."""
    visible_fraction: float
    """Fraction of the inliers that a camera sees without a wall in between (1 without cameras)."""
    cameras_in_lumen: bool
    eig_ratio: float
    margin: float
    """Relative fit-score margin over the best distinct alternative (1 = none)."""
    predicted_error_mm: float
    """Error the deformation allowance could cause along the weakest direction (mm)."""
    relative_rms: float
    checks: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)
    """(check, message) of each failed check: 'converged', 'inliers', 'rms', 'median',
    'relative_rms', 'scale', 'cameras_in_lumen', 'visibility', 'stationary', 'margin',
    'observability', 'predicted_error'."""


def fit_terms(points: np.ndarray, T: np.ndarray, target, cfg, noise_cloud: float, *, space=None,
              cameras: np.ndarray | None = None, threads: int | None = None, observability: bool = True) -> dict:
    """Residual, inlier, free-space and (with ``observability``) observability terms of pose
    ``T`` (no verdict); the fit score alone, as the search and the margin compare poses, needs
    no observability terms."""
    P = np.asarray(points, np.float64)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    X = sv.apply(T, P)
    r = target.tree.closest_points(X, threads=threads)
    dist = np.asarray(r.distances)
    faces = np.asarray(r.faces, np.int64)
    noise_mm = noise_cloud * s
    expected = float(np.hypot(noise_mm, cfg.assess_deformation_mm))
    thr = cfg.assess_inlier_sigmas * expected
    inl = dist <= thr
    rms = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else np.inf
    median = float(np.median(dist[inl])) if inl.any() else np.inf
    size_ratio = float(np.sqrt(np.mean(np.sum((X - X.mean(axis=0)) ** 2, axis=1)))) / max(expected, 1e-300)
    out = dict(dist=dist, faces=faces, inliers=inl, threshold_mm=thr, expected_rms_mm=expected, noise_mm=noise_mm, rms_mm=rms,
               median_mm=median, size_ratio=size_ratio,
               inlier_fraction=float(inl.mean()), visible_fraction=1.0, cameras_in_lumen=True, lumen_factor=1.0, scale=s)
    if space is not None and cameras is not None and len(cameras) and inl.any():
        cams = sv.apply(T, np.asarray(cameras, np.float64).reshape(-1, 3))
        path_free = True
        if len(cams) > 1:
            path_free = not space.blocked(cams[:-1], cams[1:], 0.0).any()
        inside = float(space.in_lumen(cams).mean())
        out["cameras_in_lumen"] = bool(inside == 1.0 and path_free)
        out["lumen_factor"] = lumen_factor(inside, path_free, cfg)
        idx = np.flatnonzero(inl)
        if len(idx) > cfg.assess_visibility_points:
            idx = idx[np.linspace(0, len(idx) - 1, cfg.assess_visibility_points).astype(int)]
        kc = cams if len(cams) <= 8 else cams[np.linspace(0, len(cams) - 1, 8).astype(int)]
        seen = np.zeros(len(idx), bool)
        for c in kc:
            seen |= ~space.blocked(c, X[idx], thr + 0.02 * np.linalg.norm(X[idx] - c, axis=1).max())
        out["visible_fraction"] = float(seen.mean())
    # continuous fit score in [0, 1]: a kernel of the residuals (1 at 0, 0 beyond the inlier
    # threshold) times the visible fraction and the free-space factor, 0 for a cloud too small
    # for its residual allowance to tell shapes apart
    out["big_enough"] = size_ratio >= cfg.assess_min_size_ratio
    out["fit_score"] = fit_score_at(out, thr)
    if observability:
        out.update(_observability_terms(X[inl], target.face_normals[faces[inl]], np.asarray(r.points)[inl], noise_mm, cfg))
    c = X[inl].mean(axis=0) if inl.any() else X.mean(axis=0)
    rad = float(np.sqrt(np.mean(np.sum((X[inl] - c) ** 2, axis=1)))) if inl.sum() > 3 else 0.0
    out["relative_rms"] = rms / max(rad, 1e-300)
    return out


def fit_score_at(f: dict, threshold_mm: float) -> float:
    """The fit score of :func:`fit_terms`' ``f`` with the residual kernel cut at ``threshold_mm``."""
    kern = float(np.mean(np.maximum(0.0, 1.0 - (f["dist"] / max(threshold_mm, 1e-300)) ** 2)))
    return kern * f["visible_fraction"] * f["lumen_factor"] * float(f["big_enough"])


def lumen_factor(inside_fraction: float, path_free: bool, cfg) -> float:
    """The fit score's free-space factor: the fraction of the cameras in the CT lumen, 0 below
    ``cfg.lumen_min_camera_fraction`` or with a wall between consecutive cameras."""
    return inside_fraction if path_free and inside_fraction >= cfg.lumen_min_camera_fraction else 0.0


def compared_score(f: dict, f_ref: dict) -> float:
    """The fit score of ``f`` on the residual band of ``f_ref`` in cloud units: its threshold is
    the reference's scaled by the ratio of their scales. Poses of different scales compete on how
    well the CT's shape matches the cloud's; each on its own threshold (whose deformation
    allowance is fixed in mm), a cloud shrunk to a sixth of its size fits a wrong wall better
    than the true pose fits the right one."""
    return fit_score_at(f, f_ref["threshold_mm"] * f["scale"] / max(f_ref["scale"], 1e-300))


def band_scores(fits: list[dict]) -> np.ndarray:
    """(n, n) ``S[i, j]``: pose i's fit score on pose j's band (:func:`compared_score`)."""
    return np.array([[compared_score(fi, fj) for fj in fits] for fi in fits]).reshape(len(fits), len(fits))


def rank_by_common_band(fits: list[dict]) -> np.ndarray:
    """Order (best first) of the poses whose :func:`fit_terms` are ``fits``, all scored on the
    band of the best (:func:`compared_score`).

    The best is a pose that is best on its own band (a fixed point: no pose scores higher on
    its threshold). Two poses of different scales can each be one: a cloud shrunk to a fifth
    fits a wrong wall better on its own, loose band than the true pose does there, while on the
    true pose's band it fits badly. Among such poses the best is the one that wins the pairwise
    comparisons on both bands together (the sum of the two scores of each pose), where the
    tighter band's verdict weighs in rather than whichever pose was tried first."""
    S = band_scores(fits)
    own = np.diag(S)
    fixed = [b for b in range(len(fits)) if own[b] > 0 and own[b] >= S[:, b].max()]
    if not fixed:
        return np.argsort(-own, kind="stable")
    # pair[i, j] > 0: over both of their bands pose i fits better than pose j
    F = np.array(fixed)
    pair = (own[F][:, None] + S[np.ix_(F, F)]) - (S[np.ix_(F, F)].T + own[F][None, :])
    wins = (pair > 0).sum(axis=1)
    top = np.flatnonzero(wins == wins.max())
    best = int(F[top[np.argmax(pair[top].sum(axis=1))]])
    order = np.argsort(-S[:, best], kind="stable")
    return np.concatenate([[best], order[order != best]])


def _observability_terms(X_mm: np.ndarray, normals: np.ndarray, closest_mm: np.ndarray, noise_mm: float, cfg) -> dict:
    """eig_ratio, weakest direction, deformation estimate and predicted error of inliers ``X_mm``
    on their closest CT points and face normals."""
    if len(X_mm) < 7:
        return dict(eig_ratio=0.0, weakest=np.eye(7)[3], deformation_mm=cfg.assess_deformation_mm / 2, predicted_error_mm=np.inf)
    ratio, vec = information_eig_ratio(X_mm, normals)
    signed = np.einsum("ij,ij->i", X_mm - np.asarray(closest_mm, np.float64), normals)
    deformation = deformation_estimate_mm(X_mm, normals, signed, noise_mm, cfg)
    return dict(eig_ratio=ratio, weakest=vec, deformation_mm=deformation,
                predicted_error_mm=predicted_error_mm(X_mm, normals, deformation, cfg.assess_deformation_correlation_mm))


def coarse_first(n: int) -> np.ndarray:
    """The steps 1 .. n-1 of a walk, every 2^k-th first, then the ones between (a permutation): a
    barrier between two minima lies anywhere along the walk, and the answer (whether any step
    dips) does not depend on the order, only how soon a dip is found."""
    out, seen = [], np.zeros(max(n, 1), bool)
    stride = 1 << max(0, (n - 1).bit_length() - 1) if n > 1 else 1
    while stride >= 1:
        for k in range(stride, n, stride):
            if not seen[k]:
                seen[k] = True
                out.append(k)
        stride //= 2
    return np.asarray(out, np.int64)


def on_the_flank(points: np.ndarray, T: np.ndarray, T_alt: np.ndarray, target, cfg, noise_cloud: float, *,
                 threads: int | None = None) -> bool:
    """Whether ``T_alt`` lies on the slope of ``T``'s own minimum rather than in a minimum of its
    own: the residual kernel of the fit, walked from ``T`` to ``T_alt`` in steps of at most
    ``assess_barrier_step_mm`` (RMS over the points; rotation, log-scale and translation of the
    similarity between them interpolated about the cloud's centroid), never dips below the lower
    end by ``assess_barrier_fraction``. An ICP started a ring over stops in the next minimum, behind
    a barrier; one started on a shallow slope stops where its tolerances say, on the way back:
    the first is an ambiguity, the second is not (a shallow slope is a weak direction, which
    the predicted error judges)."""
    from scipy.spatial.transform import Rotation

    P = np.asarray(points, np.float64)
    ref = P[:: max(1, len(P) // 256)]

    f_T = fit_terms(P, T, target, cfg, noise_cloud, threads=threads, observability=False)

    def kernel(Tq):  # on T's residual band in cloud units: the walk changes the scale too
        return compared_score(fit_terms(P, Tq, target, cfg, noise_cloud, threads=threads, observability=False), f_T)

    D = T_alt @ np.linalg.inv(T)  # CT frame: T_alt = D T
    s = float(np.cbrt(np.linalg.det(D[:3, :3])))
    w = Rotation.from_matrix(D[:3, :3] / s).as_rotvec()
    c = sv.apply(T, ref).mean(axis=0)
    t = sv.apply(D, c[None])[0] - c
    dist = float(np.sqrt(np.mean(np.sum((sv.apply(T_alt, ref) - sv.apply(T, ref)) ** 2, axis=1))))
    n = int(np.ceil(dist / cfg.assess_barrier_step_mm))
    floor = min(kernel(T), kernel(T_alt)) * (1.0 - cfg.assess_barrier_fraction)
    if floor <= 0.0:  # the kernel is never negative: no step can dip below (a cloud too small scores 0 everywhere)
        return True
    for a in coarse_first(n) / n:
        A = s ** a * sv.rodrigues(w * a)
        Da = np.eye(4)
        Da[:3, :3] = A
        Da[:3, 3] = c + a * t - A @ c
        if kernel(Da @ T) < floor:
            return False
    return True


def _residual_failures(f: dict, cfg, *, with_cameras: bool) -> list[tuple[str, str]]:
    """The checks of the residuals against the cloud's own noise, the scale and the free space."""
    out: list[tuple[str, str]] = []
    if f["inlier_fraction"] < cfg.min_inlier_fraction:
        out.append(("inliers", f"only {f['inlier_fraction']:.0%} of the points lie within {f['threshold_mm']:.2g} mm "
                               f"({cfg.assess_inlier_sigmas:g} x the expected {f['expected_rms_mm']:.2g} mm) of the CT"))
    if not (f["rms_mm"] <= cfg.assess_max_rms_ratio * f["expected_rms_mm"]):
        out.append(("rms", f"inlier RMS {f['rms_mm']:.3g} mm > {cfg.assess_max_rms_ratio:g} x the expected {f['expected_rms_mm']:.2g} mm"))
    # the RMS of residuals cut at the inlier threshold stays small even when they spread evenly
    # up to it (a wrong pose that grazes the walls); their median does not: a Gaussian with
    # assess_max_rms_ratio x the expected RMS has its median at 0.674 x that
    max_median = 0.674 * cfg.assess_max_rms_ratio * f["expected_rms_mm"]
    if not (f["median_mm"] <= max_median):
        out.append(("median", f"inlier median distance {f['median_mm']:.3g} mm > {max_median:.3g} mm (residuals spread "
                              f"evenly up to the inlier threshold, not like noise of {f['expected_rms_mm']:.2g} mm)"))
    if not (f["relative_rms"] <= cfg.max_relative_rms) and not with_cameras:
        # (the bare cloud's sanity check; with cameras the expected residual above is the test)
        out.append(("relative_rms", f"RMS is {f['relative_rms']:.3f} of the cloud radius > {cfg.max_relative_rms}"))
    if not (cfg.min_scale <= f["scale"] <= cfg.max_scale):
        out.append(("scale", f"scale {f['scale']:.3g} outside [{cfg.min_scale}, {cfg.max_scale}]"))
    if not (f["size_ratio"] >= cfg.assess_min_size_ratio):
        out.append(("size", f"the cloud registers {f['size_ratio'] * f['expected_rms_mm']:.2g} mm across (RMS radius), under "
                            f"{cfg.assess_min_size_ratio:g} x its expected residual {f['expected_rms_mm']:.2g} mm: "
                            "a cloud this small fits any wall (scale {:.3g})".format(f["scale"])))
    if not f["cameras_in_lumen"]:
        out.append(("cameras_in_lumen", "free space: a camera lies outside the CT lumen or behind a wall"))
    if f["visible_fraction"] < cfg.assess_min_visible_fraction:
        out.append(("visibility", f"free space: only {f['visible_fraction']:.0%} of the inliers are visible from a camera "
                                  "(a CT wall lies between them)"))
    return out


def _stationary_failure(P: np.ndarray, T: np.ndarray, ref: np.ndarray, f: dict, target, cfg,
                        threads: int | None) -> list[tuple[str, str]]:
    """A refinement from ``T`` must leave it where it is: residuals can look right on a pose a
    degree or two off."""
    if not (cfg.assess_stationary_mm > 0 and f["inliers"].sum() >= 7):
        return []
    from pipeline.register.icp import fine_options, run_icp

    idx = np.linspace(0, len(P) - 1, min(len(P), cfg.refine_points)).astype(np.int64)
    T_min = run_icp(P[idx], target, T, fine_options(cfg, T, threads)).T
    d = sv.apply(T_min, ref) - sv.apply(T, ref)
    moved = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    if moved > cfg.assess_stationary_mm:
        return [("stationary", f"not at a minimum of the fit: a refinement moves it by {moved:.2g} mm "
                               f"(> {cfg.assess_stationary_mm:g})")]
    return []


def _margin(P: np.ndarray, T: np.ndarray, ref: np.ndarray, f: dict, alternatives, target, cfg, noise_cloud: float,
            space, cameras, threads: int | None) -> tuple[float, int]:
    """(relative fit-score margin of ``T`` over the best distinct alternative in a minimum of its
    own (1 = none), alternatives set aside as on the slope of ``T``'s minimum)."""
    margin, flank = 1.0, 0
    for Ta in alternatives:
        d = sv.apply(Ta, ref) - sv.apply(T, ref)
        if np.sqrt(np.mean(np.sum(d * d, axis=1))) <= cfg.assess_distinct_mm:
            continue
        fa = fit_terms(P, Ta, target, cfg, noise_cloud, space=space, cameras=cameras, threads=threads, observability=False)
        score_a = compared_score(fa, f)
        m = (f["fit_score"] - score_a) / max(f["fit_score"], score_a, 1e-300)
        if m < cfg.assess_min_margin and on_the_flank(P, T, Ta, target, cfg, noise_cloud, threads=threads):
            flank += 1  # not a minimum of its own: how far along its slope the pose may lie is the predicted error's
            continue
        margin = min(margin, float(m))
    return margin, flank


def assess_pose(points: np.ndarray, T: np.ndarray, target, cfg, *, space=None, cameras=None,
                alternatives: list[np.ndarray] = (), converged: bool = True, reason: str = "converged",
                noise_cloud: float | None = None, threads: int | None = None) -> Assessment:
    """The verdict on ``T_ct_from_cloud`` ``T`` for ``points`` (see the module docstring).

    Args:
        alternatives: other poses the search refined; the best one more than
            ``cfg.assess_distinct_mm`` from ``T`` and in a minimum of its own gives the margin.
        converged, reason: the refinement's convergence (a failure is a failed check).
    """
    P = np.asarray(points, np.float64)
    if noise_cloud is None:
        noise_cloud = cloud_noise(P)
    f = fit_terms(P, T, target, cfg, noise_cloud, space=space, cameras=cameras, threads=threads)
    failures: list[tuple[str, str]] = []  # (check, message), in the order the checks run
    if not converged:
        failures.append(("converged", f"did not converge ({reason})"))
    failures += _residual_failures(f, cfg, with_cameras=space is not None and cameras is not None)
    ref = P[:: max(1, len(P) // 256)]
    failures += _stationary_failure(P, T, ref, f, target, cfg, threads)
    margin, flank = _margin(P, T, ref, f, alternatives, target, cfg, noise_cloud, space, cameras, threads)
    if margin < cfg.assess_min_margin:
        failures.append(("margin", f"ambiguous: a pose more than {cfg.assess_distinct_mm:g} mm away fits within {max(margin, 0):.0%} of the best"))
    if f["eig_ratio"] < cfg.min_eig_ratio:
        failures.append(("observability", f"unobservable: the view {weakest_mode(f['weakest'])} (information ratio "
                                          f"{f['eig_ratio']:.2g} < {cfg.min_eig_ratio})"))
    if not (f["predicted_error_mm"] <= cfg.assess_max_predicted_error_mm):
        failures.append(("predicted_error", f"weakly observable: a smooth deformation of {f['deformation_mm']:.2g} mm RMS "
                                            f"(what the residuals allow) could move it by ~{f['predicted_error_mm']:.2g} mm "
                                            f"(> {cfg.assess_max_predicted_error_mm:g}); the view {weakest_mode(f['weakest'])}"))
    success = not failures
    conf = 0.0
    if success:
        conf = float(min(1.0, margin / (3 * cfg.assess_min_margin))
                     * min(1.0, cfg.assess_max_predicted_error_mm / max(2 * f["predicted_error_mm"], 1e-300)))
        conf = max(conf, 1e-3)
    return Assessment(
        success=success, confidence=conf, failure_reason="; ".join(m for _, m in failures), fit_score=f["fit_score"],
        inlier_fraction=f["inlier_fraction"], inlier_threshold_mm=f["threshold_mm"], rms_mm=f["rms_mm"],
        expected_rms_mm=f["expected_rms_mm"], cloud_noise_mm=f["noise_mm"], visible_fraction=f["visible_fraction"],
        cameras_in_lumen=f["cameras_in_lumen"], eig_ratio=f["eig_ratio"], margin=margin, predicted_error_mm=f["predicted_error_mm"], relative_rms=f["relative_rms"],
        checks={"free_space_tested": space is not None and cameras is not None, "flank_alternatives": flank}, failures=failures,
    )
