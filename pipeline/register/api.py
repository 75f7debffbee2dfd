"""Array API of the registration: :func:`register_points` -> :class:`Registration`.

Stages: automatic initialisation (or a given transform / landmarks), batched coarse ICP over
all candidates, refine of the best distinct few, fine ICP with robust inlier threshold and
warm-started closest points, then an honest assessment (success, confidence, failure reason).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.log import get_logger
from pipeline.register import init as ini
from pipeline.register import matching as mt
from pipeline.register import solvers as sv
from pipeline.register.config import RegisterConfig
from pipeline.register.assess import assess_pose, cloud_noise, compared_score, fit_terms, rank_by_common_band
from pipeline.register.freespace import FreeSpace
from pipeline.register.icp import IcpOptions, fine_options, run_icp
from pipeline.register.probe import ProbeResult, probe_weak_modes
from pipeline.register.search import Prior, bare_search, camera_search
from pipeline.sampling import subsample_indices

log = get_logger(__name__)


@dataclass
class Registration:
    """Result of :func:`register_points`."""

    T_ct_from_cloud: np.ndarray
    """4x4 similarity (scale included) mapping cloud points to CT mm."""
    scale: float
    """CT mm per cloud unit."""
    rms_mm: float
    """RMS distance of the inliers to the CT mesh (CT mm)."""
    inlier_fraction: float
    """Fraction of the cloud's points within the inlier threshold."""
    inlier_threshold_mm: float
    """Distance below which a point is an inlier (robust sigmas of the core residuals)."""
    iterations: int
    """Fine-stage iterations (subsample plus full resolution)."""
    converged: bool
    """The fine stage met the convergence test on the change of the transform."""
    reason: str
    """Why the fine stage stopped: 'converged', 'max_iterations', 'degenerate', ..."""
    success: bool
    """All checks passed: converged, inliers, relative RMS, scale range, margin."""
    confidence: float
    """0..1: relative margin of the trimmed residual over the best distinct alternative (1 when
    no distinct alternative survived the search), 0 when a check failed."""
    failure_reason: str
    """Empty on success; otherwise the failed checks, '; '-separated."""
    history: list[dict] = field(default_factory=list)
    """Per-iteration records of the refine and fine stages."""
    timings: dict = field(default_factory=dict)
    """Wall seconds per stage: 'init', 'coarse', 'refine', 'fine', 'total'; 'fine_cpu' = process
    CPU seconds of the fine stage (all threads)."""
    candidates: int = 0
    """Number of initial candidates of the automatic initialisation."""
    relative_rms: float = float("nan")
    """``rms_mm`` divided by the RMS radius of the aligned inliers."""
    margin: float = 1.0
    """Relative margin to the best distinct alternative (1 = none): fit score (inlier x visible
    fraction) with camera centres, trimmed residual without."""
    eig_ratio: float = float("nan")
    """Observability: smallest/largest eigenvalue of the normalised 7x7 point-to-plane
    information matrix at the result (< ``min_eig_ratio``: flagged unobservable)."""
    expected_rms_mm: float = float("nan")
    """RMS the inliers should have given the cloud's own noise and the deformation allowance."""
    visible_fraction: float = float("nan")
    """Fraction of the inliers a camera sees without a CT wall in between (NaN without cameras)."""
    search: str = "bare"
    """'cameras', 'cameras+prior', 'bare' (no camera centres) or 'bare+init'."""
    predicted_error_mm: float = float("nan")
    """Error (mm) the deformation allowance could cause along the fit's weakest direction."""

    def to_json(self) -> dict:
        """JSON-ready dict (the ``registration.json`` fields)."""
        return {
            "T_ct_from_cloud": np.asarray(self.T_ct_from_cloud).tolist(),
            "scale": self.scale,
            "rms_mm": self.rms_mm,
            "inlier_fraction": self.inlier_fraction,
            "inlier_threshold_mm": self.inlier_threshold_mm,
            "iterations": self.iterations,
            "converged": self.converged,
            "reason": self.reason,
            "success": self.success,
            "confidence": self.confidence,
            "failure_reason": self.failure_reason,
            "relative_rms": self.relative_rms,
            "margin": self.margin,
            "eig_ratio": self.eig_ratio,
            "expected_rms_mm": self.expected_rms_mm,
            "visible_fraction": self.visible_fraction,
            "search": self.search,
            "predicted_error_mm": self.predicted_error_mm,
            "candidates": self.candidates,
            "history": self.history,
            "timings": self.timings,
        }


#: the verdict's checks that apply to a bare cloud (no free space without cameras; its margin
#: and convergence come from the bare search and ICP above)
_BARE_CLOUD_CHECKS = ("inliers", "rms", "median", "stationary", "margin", "observability", "predicted_error")


def landmark_transform(cloud_landmarks: np.ndarray, ct_landmarks: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Similarity from >= 3 paired landmarks (cloud units -> CT mm), Umeyama least squares."""
    a = np.asarray(cloud_landmarks, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(ct_landmarks, dtype=np.float64).reshape(-1, 3)
    if len(a) != len(b) or len(a) < 3:
        raise ValueError(f"need >= 3 paired landmarks, got {len(a)} and {len(b)}")
    return sv.umeyama(a, b, with_scale=with_scale)


def _fine_then_full(P: np.ndarray, target: mt.Target, T_start: np.ndarray, fine_opts: IcpOptions,
                    cfg: RegisterConfig, rng: np.random.Generator, *, hints_all: np.ndarray | None = None):
    """Robust ICP on a subsample of ``P`` from ``T_start``, then ``cfg.full_iterations`` on all of
    it warm-started from the subsample's closest faces.

    ``hints_all`` (N,) closest-face hints for every point (-1 = none), updated in place; ``None``
    starts the subsample cold. Returns ``(last IcpResult, history, iterations, converged, reason,
    subsample indices)``.
    """
    idx_f = subsample_indices(len(P), cfg.fine_points, rng)
    fine = run_icp(P[idx_f], target, T_start, fine_opts, hints=None if hints_all is None else hints_all[idx_f])
    history = list(fine.history)
    iterations, converged, reason = fine.iterations, fine.converged, fine.reason
    if hints_all is not None:
        hints_all[idx_f] = fine.matches.faces
    if len(idx_f) < len(P) and cfg.full_iterations > 0:
        if hints_all is None:
            hints_all = np.full(len(P), -1, dtype=np.int64)
            hints_all[idx_f] = fine.matches.faces
        full_opts = IcpOptions(**{**fine_opts.__dict__, "iterations": cfg.full_iterations, "stage": "full"})
        full = run_icp(P, target, fine.T, full_opts, hints=hints_all)
        history += full.history
        iterations += full.iterations
        if full.converged or full.iterations == cfg.full_iterations:
            # converged on the subsample; the full-resolution polish keeps that verdict unless
            # it diverged
            converged = converged and full.reason in ("converged", "max_iterations")
        else:
            converged, reason = False, full.reason
        fine = full
    return fine, history, iterations, converged, reason, idx_f


def register_points(
    points: np.ndarray,
    tree,
    vertices: np.ndarray,
    faces: np.ndarray,
    cfg: RegisterConfig | None = None,
    *,
    T_init: np.ndarray | None = None,
    target: mt.Target | None = None,
    cameras: np.ndarray | None = None,
    prior: "Prior | None" = None,
    space: "FreeSpace | None" = None,
) -> Registration:
    """Similarity registration of a point cloud to a triangle mesh.

    Args:
        points: (N,3) cloud in its own (arbitrary, unscaled) units.
        tree: ``pipeline.spatial.CovarianceTree`` over ``vertices``/``faces``.
        vertices: (V,3) CT mesh vertices in mm.
        faces: (F,3) triangles.
        cfg: options (defaults when None).
        T_init: optional 4x4 initial ``T_ct_from_cloud``. With camera centres it is a prior
            (the search restricted to ``cfg.init_tolerance_*`` around it); without, a local ICP start.
        target: a prepared :class:`~pipeline.register.matching.Target` to reuse across calls.
        cameras: (K,3) camera centres in the cloud's frame (SfM): enables the camera search
            and the free-space checks (:mod:`pipeline.register.search`, :mod:`~.assess`).
        prior: a :class:`~pipeline.register.search.Prior` (overrides ``T_init``).
        space: a prepared :class:`~pipeline.register.freespace.FreeSpace` of the mesh.

    Returns:
        :class:`Registration`; ``success`` is False (with ``failure_reason``) when the result
        cannot be trusted. Raises ``ValueError`` on fewer than 10 finite points.

    Example:
        >>> reg = register_points(cloud, CovarianceTree(V, F), V, F)
        >>> aligned = cloud @ reg.T_ct_from_cloud[:3, :3].T + reg.T_ct_from_cloud[:3, 3]
    """
    cfg = cfg or RegisterConfig()
    t_start = time.perf_counter()
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be (N,3), got {P.shape}")
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < 10:
        raise ValueError(f"need at least 10 finite points, got {len(P)}")
    if cfg.method not in ("point_to_plane", "point_to_point"):
        raise ValueError(f"method must be 'point_to_plane' or 'point_to_point', got {cfg.method!r}")
    threads = cfg.threads or None
    rng = np.random.default_rng(cfg.seed)
    if target is None:
        target = mt.Target.from_mesh(vertices, faces, tree, seed=cfg.seed)
    if cameras is not None:
        C = np.asarray(cameras, dtype=np.float64).reshape(-1, 3)
        C = C[np.all(np.isfinite(C), axis=1)]
        if len(C) == 0:
            raise ValueError("cameras must hold at least one finite (3,) centre")
        if prior is None and T_init is not None:
            prior = Prior(np.asarray(T_init, np.float64), cfg.init_tolerance_mm, cfg.init_tolerance_deg, cfg.init_tolerance_scale)
        return _register_with_cameras(P, C, target, vertices, faces, cfg, prior=prior, space=space,
                                      threads=threads, rng=rng, t_start=t_start)
    return _register_bare(P, target, cfg, T_init=T_init, threads=threads, rng=rng, t_start=t_start)


def _register_bare(P: np.ndarray, target: mt.Target, cfg: RegisterConfig, *, T_init, threads: int | None,
                   rng: np.random.Generator, t_start: float) -> Registration:
    """Without camera centres: the bare search (or a local start from ``T_init``), the refinement
    (fine ICP, then the probe of the weak directions) and the verdict."""
    timings: dict[str, float] = {}
    history: list[dict] = []
    centre = P.mean(axis=0)
    cloud_radius = float(np.sqrt(np.mean(np.sum((P - centre) ** 2, axis=1))))

    refine_opts = _refine_options(cfg, threads)
    idx_ref = subsample_indices(len(P), cfg.refine_points, rng)
    P_ref = P[idx_ref]
    if T_init is None:
        best, margin, n_candidates = _bare_starts(P, P_ref, target, cfg, refine_opts, cloud_radius,
                                                  threads=threads, rng=rng, timings=timings)
        history += best.history
        T_start = best.T
    else:
        n_candidates, margin = 0, 1.0
        t0 = time.perf_counter()
        best = run_icp(P_ref, target, np.asarray(T_init, dtype=np.float64), refine_opts)
        history += best.history
        T_start = best.T
        timings["refine"] = time.perf_counter() - t0
    # warm starts across stages: each point keeps the face it last matched (-1 = none yet)
    hints_all = np.full(len(P), -1, dtype=np.int64)
    hints_all[idx_ref] = best.matches.faces

    # fine stage: robust threshold, warm-started closest points, then full resolution
    t0 = time.perf_counter()
    c0 = time.process_time()
    fine_opts = fine_options(cfg, T_start, threads)
    fine, fine_history, iterations, converged, reason, idx_f = _fine_then_full(
        P, target, T_start, fine_opts, cfg, rng, hints_all=hints_all)
    history += fine_history
    timings["fine"] = time.perf_counter() - t0
    timings["fine_cpu"] = time.process_time() - c0
    timings["total"] = time.perf_counter() - t_start

    # neighbouring minima along the weak directions: a better one takes over, the others
    # are the verdict's alternatives
    t0 = time.perf_counter()
    P_v = P if len(P) <= 20000 else P[idx_f]
    noise_v = cloud_noise(P_v)
    probe = _probe(P_ref, fine.T, target, cfg, noise_v, threads=threads)
    if probe.moves:
        fine, fine_history, iterations, converged, reason, idx_f = _fine_then_full(
            P, target, probe.T_ct_from_cloud, fine_options(cfg, probe.T_ct_from_cloud, threads), cfg, rng, hints_all=None)
        history += fine_history
    timings["probe"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start

    return _bare_verdict(P, P_v, idx_f, fine, probe, margin, converged=converged, reason=reason, iterations=iterations,
                         history=history, timings=timings, n_candidates=n_candidates, noise_v=noise_v, target=target,
                         cfg=cfg, threads=threads)


def _bare_starts(P: np.ndarray, P_ref: np.ndarray, target: mt.Target, cfg: RegisterConfig, refine_opts: IcpOptions,
                 cloud_radius: float, *, threads: int | None, rng: np.random.Generator, timings: dict):
    """The bare search: principal-axes candidates, two batched coarse ICP rounds, the best distinct
    few refined, the runner-up polished for the margin. Returns ``(best refine outcome, margin,
    candidates)``; fills ``timings`` 'init', 'coarse', 'refine'."""
    margin = 1.0
    t0 = time.perf_counter()
    idx_c = subsample_indices(len(P), cfg.coarse_points, rng)
    Ts, s_nom = ini.candidate_transforms(
        P[idx_c], target, positions=cfg.positions, roll_samples=cfg.roll_samples,
        so3=cfg.so3_samples, scale_factors=list(cfg.scale_factors), seed=cfg.seed,
    )
    n_candidates = len(Ts)
    # matches farther than the cloud's thickness (at the largest nominal scale) are
    # rejected by the coarse rounds: right candidates keep theirs, far-off ones are cheap
    bound = float(np.max(s_nom) * ini.principal_frame(P[idx_c]).thickness)
    timings["init"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    Ts, scores = ini.batched_coarse_icp(
        P[idx_c], target, Ts, s_nom, iterations=cfg.coarse_iterations,
        trim_fraction=cfg.trim_fraction, with_scale=cfg.estimate_scale, threads=threads,
        max_distance=bound,
    )
    order = np.argsort(scores)[: cfg.coarse_keep]
    Ts, s_nom = Ts[order], s_nom[order]
    idx_c2 = subsample_indices(len(P), cfg.coarse2_points, rng)
    Ts, scores = ini.batched_coarse_icp(
        P[idx_c2], target, Ts, s_nom, iterations=cfg.coarse2_iterations,
        trim_fraction=cfg.trim_fraction, with_scale=cfg.estimate_scale, threads=threads,
        max_distance=bound,
    )
    timings["coarse"] = time.perf_counter() - t0
    # refine the best distinct few
    t0 = time.perf_counter()
    picked: list[np.ndarray] = []
    for i in np.argsort(scores):
        s_i = np.cbrt(np.linalg.det(Ts[i][:3, :3]))
        if all(ini.distinct(Ts[i], T, P_ref, 0.05 * cloud_radius * s_i) for T in picked):
            picked.append(Ts[i])
        if len(picked) >= cfg.refine_candidates:
            break
    refined = []
    for T in picked:
        out = run_icp(P_ref, target, T, refine_opts)  # distinct poses: no shared hints
        s_o = np.cbrt(np.linalg.det(out.T[:3, :3]))
        refined.append((out.trimmed_rms_mm / s_o, out))
    refined.sort(key=lambda r: r[0])
    best_score, best = refined[0]
    polished_best = None
    for score, out in refined[1:]:
        s_b = np.cbrt(np.linalg.det(best.T[:3, :3]))
        tol = 0.05 * cloud_radius * s_b
        if not ini.distinct(out.T, best.T, P_ref, tol):
            continue
        margin = float((score - best_score) / max(score, 1e-300))
        if margin >= cfg.min_margin:
            break
        # The trimmed residual has plateaus: two starts in one basin can stall apart
        # (sliding or rolling in a tube). Before calling the fit ambiguous, polish both
        # with the fine stage's robust objective; if they meet, the runner-up is no
        # alternative and the next distinct candidate (if any) gives the margin.
        if polished_best is None:
            polished_best = run_icp(P_ref, target, best.T, fine_options(cfg, best.T, threads))
        polished = run_icp(P_ref, target, out.T, fine_options(cfg, out.T, threads))
        # polished fits in one basin can still stall apart along a flat valley: only one
        # that lands a quarter of the cloud's radius away is an alternative
        if not ini.distinct(polished.T, polished_best.T, P_ref, 5.0 * tol):
            margin = 1.0
            continue
        s_p = np.cbrt(np.linalg.det(polished.T[:3, :3]))
        score_b = polished_best.trimmed_rms_mm / np.cbrt(np.linalg.det(polished_best.T[:3, :3]))
        score_p = polished.trimmed_rms_mm / s_p
        margin = float(abs(score_p - score_b) / max(score_p, score_b, 1e-300))
        if score_p < score_b:  # the polished runner-up fits better: it is the start
            best, polished_best = polished, polished
        break
    timings["refine"] = time.perf_counter() - t0
    return best, margin, n_candidates


def _bare_verdict(P, P_v, idx_f, fine, probe, margin, *, converged, reason, iterations, history, timings, n_candidates,
                  noise_v, target, cfg, threads) -> Registration:
    """The verdict on a bare cloud: the fine ICP's own checks, the bare search's margin and the
    honest verdict's checks that need no camera centres (``_BARE_CLOUD_CHECKS``)."""
    T = fine.T
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    m = fine.matches
    keep = m.weights > 0
    aligned = sv.apply(T, P[idx_f] if len(m.distances) != len(P) else P)
    inl = aligned[keep]
    inl_radius = float(np.sqrt(np.mean(np.sum((inl - inl.mean(axis=0)) ** 2, axis=1)))) if keep.sum() > 3 else 0.0
    rel_rms = fine.rms_mm / max(inl_radius, 1e-300)
    failures = []
    if not converged:
        failures.append(f"did not converge ({reason})")
    if fine.inlier_fraction < cfg.min_inlier_fraction:
        failures.append(f"inlier fraction {fine.inlier_fraction:.2f} < {cfg.min_inlier_fraction}")
    if not (rel_rms <= cfg.max_relative_rms):
        failures.append(f"RMS {fine.rms_mm:.3g} mm is {rel_rms:.3f} of the cloud radius > {cfg.max_relative_rms}")
    if not (cfg.min_scale <= scale <= cfg.max_scale):
        failures.append(f"scale {scale:.3g} outside [{cfg.min_scale}, {cfg.max_scale}]")
    if margin < cfg.min_margin:
        failures.append(f"ambiguous: a distinct alternative fits within {margin:.0%} of the best")
    # checks of the honest verdict that a bare cloud allows (no free space without cameras)
    verdict = assess_pose(P_v, T, target, cfg, threads=threads, alternatives=probe.alternatives, noise_cloud=noise_v)
    failures += [msg for check, msg in verdict.failures if check in _BARE_CLOUD_CHECKS]
    success = not failures
    reg = Registration(
        T_ct_from_cloud=T,
        scale=scale,
        rms_mm=fine.rms_mm,
        inlier_fraction=fine.inlier_fraction,
        inlier_threshold_mm=m.threshold_mm,
        iterations=iterations,
        converged=converged,
        reason=reason,
        success=success,
        confidence=float(np.clip(margin, 0.0, 1.0)) if success else 0.0,
        failure_reason="; ".join(failures),
        history=history,
        timings=timings,
        candidates=n_candidates,
        relative_rms=float(rel_rms),
        margin=margin,
        eig_ratio=verdict.eig_ratio,
        expected_rms_mm=verdict.expected_rms_mm,
        predicted_error_mm=verdict.predicted_error_mm,
    )
    log.debug("registration: %s", {k: v for k, v in reg.to_json().items() if k != "history"})
    return reg




def _refine_options(cfg: RegisterConfig, threads: int | None) -> IcpOptions:
    return IcpOptions(
        iterations=cfg.refine_iterations, metric=cfg.method, weighting="trim", trim_fraction=cfg.trim_fraction,
        with_scale=cfg.estimate_scale, threads=threads, rotation_tol_deg=cfg.rotation_tol_deg * 10,
        translation_tol=cfg.translation_tol * 10, stage="refine",
    )


def _probe(P_ref: np.ndarray, T: np.ndarray, target: mt.Target, cfg: RegisterConfig, noise: float, *, space=None,
           cameras=None, threads: int | None = None) -> ProbeResult:
    """Neighbouring minima along the weak directions of the fit at ``T`` (:mod:`~.probe`)."""

    f_T = fit_terms(P_ref, T, target, cfg, noise, space=space, cameras=cameras, threads=threads, observability=False)

    def score(Tq):  # on T's residual band in cloud units (the probe's steps change the scale)
        f = fit_terms(P_ref, Tq, target, cfg, noise, space=space, cameras=cameras, threads=threads, observability=False)
        inl = f["inliers"]
        return compared_score(f, f_T), sv.apply(Tq, P_ref[inl]), target.face_normals[f["faces"][inl]]

    return probe_weak_modes(P_ref, T, target, cfg, score,
                            lambda Tq: run_icp(P_ref, target, Tq, fine_options(cfg, Tq, threads)).T)


def refine_pose(P: np.ndarray, target: mt.Target, T_start: np.ndarray, cfg: RegisterConfig, *,
                threads: int | None, rng: np.random.Generator) -> tuple[np.ndarray, bool, str, int, list[dict], dict]:
    """The refinement (search / refine / assess): robust point-to-plane similarity ICP on a
    subsample from ``T_start``, then a few full-resolution iterations.

    Returns ``(T, converged, reason, iterations, history, timings)``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    fine_opts = fine_options(cfg, T_start, threads)
    fine, history, iterations, converged, reason, _ = _fine_then_full(P, target, T_start, fine_opts, cfg, rng)
    return fine.T, converged, reason, iterations, history, {"fine": time.perf_counter() - t0, "fine_cpu": time.process_time() - c0}


#: verdict checks that only say how far the data pin the pose down: a second search cannot help
_OBSERVABILITY_CHECKS = ("observability", "predicted_error")


def _register_with_cameras(P, C, target, vertices, faces, cfg: RegisterConfig, *, prior, space, threads, rng,
                           t_start) -> Registration:
    """Search with the camera centres, refine the distinct starts, assess the best against them;
    when the verdict fails on the fit itself, search once more, finer, and judge the best of both."""
    timings: dict[str, float] = {}
    if space is None:
        space = getattr(target, "_free_space", None) or FreeSpace(vertices, faces)
        target._free_space = space  # built once per mesh (the lumen table is cached on it)
    noise = cloud_noise(P, seed=cfg.seed)
    P_ref = P[subsample_indices(len(P), cfg.refine_points, rng)]
    res, refined = _search_and_refine(P, C, P_ref, target, space, cfg, noise, prior=prior, threads=threads,
                                      seed=cfg.seed, timings=timings)
    memo: dict = {}
    retry_starts = [h.T_ct_from_cloud for h in res.hypotheses[cfg.prior_starts:]] if prior is not None else []
    t2: dict[str, float] = {}
    if retry_starts and not refined[0][0]["cameras_in_lumen"]:
        # the best refined start already fails free space: refine the kept further starts before
        # the (costly) verdict, which would fail on it
        refined = _with_more_starts(refined, retry_starts, P_ref, target, space, C, cfg, noise, threads=threads, timings=t2)
        retry_starts = []
    T, v, fit = _judge(P, C, P_ref, refined, target, space, cfg, noise, threads=threads, rng=rng, timings=timings, memo=memo)
    candidates = res.evaluated
    if retry_starts and v.failures and any(k not in _OBSERVABILITY_CHECKS for k, _ in v.failures):
        # the prior's search keeps more starts than it refines: the true basin may rank below them
        both = _with_more_starts(refined, retry_starts, P_ref, target, space, C, cfg, noise, threads=threads, timings=t2)
        T, v, fit = _judge(P, C, P_ref, both, target, space, cfg, noise, threads=threads, rng=rng, timings=t2, memo=memo)
    timings.update({f"retry_{k}": x for k, x in t2.items()})
    if cfg.search_retry and prior is None and v.failures and (
            cfg.search_retry_on_weak or any(k not in _OBSERVABILITY_CHECKS for k, _ in v.failures)):
        # the fit fails on its residuals, free space, margin or convergence (or, in a narrow
        # lumen, a wrong pose fails only as weakly observable): the grid search likely missed
        # the true pose's basin (its table scores it a few mm and degrees off)
        cfg2 = cfg.retry_search()
        t2: dict[str, float] = {}
        res2, refined2 = _search_and_refine(P, C, P_ref, target, space, cfg2, noise, prior=None, threads=threads,
                                            seed=cfg.seed + 1, timings=t2)
        both = refined + refined2
        both = [both[k] for k in rank_by_common_band([f for f, _ in both])]
        T, v, fit = _judge(P, C, P_ref, both, target, space, cfg, noise, threads=threads, rng=rng, timings=t2, memo=memo)
        timings.update({f"retry_{k}": x for k, x in t2.items()})
        candidates += res2.evaluated
    timings["total"] = time.perf_counter() - t_start
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    converged, reason, iterations, history = fit
    reg = Registration(
        T_ct_from_cloud=T, scale=scale, rms_mm=v.rms_mm, inlier_fraction=v.inlier_fraction,
        inlier_threshold_mm=v.inlier_threshold_mm, iterations=iterations, converged=converged, reason=reason,
        success=v.success, confidence=v.confidence, failure_reason=v.failure_reason,
        history=history, timings=timings, candidates=candidates, relative_rms=v.relative_rms,
        margin=v.margin, eig_ratio=v.eig_ratio, expected_rms_mm=v.expected_rms_mm,
        visible_fraction=v.visible_fraction, search="cameras+prior" if prior is not None else "cameras",
        predicted_error_mm=v.predicted_error_mm,
    )
    log.debug("registration: %s", {k: val for k, val in reg.to_json().items() if k != "history"})
    return reg


def _search_and_refine(P, C, P_ref, target, space, cfg: RegisterConfig, noise: float, *, prior, threads, seed: int,
                       timings: dict) -> tuple:
    """The camera search's distinct starts, each refined a little: (search result, [(fit terms,
    ICP result)] best first on a common residual band)."""
    t0 = time.perf_counter()
    res = camera_search(P, C, target, space, cfg, prior=prior, threads=threads, seed=seed)
    timings["search"] = time.perf_counter() - t0
    timings.update({f"search_{k}": v for k, v in res.timings.items()})
    # with a prior the search keeps further starts for a retry (``prior_retry_starts``)
    hyps = res.hypotheses if prior is None else res.hypotheses[:cfg.prior_starts]
    starts = [h.T_ct_from_cloud for h in hyps]
    if not starts:  # no hypothesis put the cameras in the lumen: the bare search still gives a pose
        starts = [h.T_ct_from_cloud for h in bare_search(P, target, cfg, prior=prior, threads=threads, seed=seed).hypotheses]
    refined = _refine_starts(starts, P_ref, target, space, C, cfg, noise, threads=threads, timings=timings)
    return res, [refined[k] for k in rank_by_common_band([f for f, _ in refined])]


def _with_more_starts(refined: list, starts: list, P_ref, target, space, C, cfg: RegisterConfig, noise: float, *,
                      threads, timings: dict) -> list:
    """``refined`` and the ``starts`` refined too, best first on a common residual band."""
    both = refined + _refine_starts(starts, P_ref, target, space, C, cfg, noise, threads=threads, timings=timings)
    return [both[k] for k in rank_by_common_band([f for f, _ in both])]


def _refine_starts(starts: list, P_ref, target, space, C, cfg: RegisterConfig, noise: float, *, threads,
                   timings: dict) -> list:
    """[(fit terms, ICP result)] of each start refined a little, in the order of ``starts``."""
    t0 = time.perf_counter()
    refined = []
    for T in starts:
        # the search's scale comes from the rays' depths (robust): the refinement may correct
        # it, not run away with it (a shrinking cloud fits any wall)
        s0 = float(np.cbrt(np.linalg.det(T[:3, :3])))
        opts = _refine_options(cfg, threads)
        opts.scale_bounds = (s0 / cfg.refine_scale_range, s0 * cfg.refine_scale_range)
        out = run_icp(P_ref, target, T, opts)
        refined.append((fit_terms(P_ref, out.T, target, cfg, noise, space=space, cameras=C, threads=threads, observability=False), out))
    timings["refine"] = timings.get("refine", 0.0) + time.perf_counter() - t0
    return refined


def _judge(P, C, P_ref, refined: list, target, space, cfg: RegisterConfig, noise: float, *, threads, rng,
           timings: dict, memo: dict) -> tuple:
    """Fine ICP of the best refined start, the probe of its weak directions, then the verdict
    against the other starts: (T_ct_from_cloud, assessment, (converged, reason, iterations,
    history)). ``memo`` keeps the fine ICP and probe of a start and the polished alternatives
    between calls: a second search that leaves the best start as it was only adds alternatives."""
    best = refined[0][1]
    if memo.get("best") is best:
        T, converged, reason, iterations, history, probe = memo["judged"]
        history = list(history)
    else:
        T, converged, reason, iterations, history, t_fine = refine_pose(P, target, best.T, cfg, threads=threads, rng=rng)
        timings.update(t_fine)
        t0 = time.perf_counter()
        probe = _probe(P_ref, T, target, cfg, noise, space=space, cameras=C, threads=threads)
        if probe.moves:  # the refinement sat in a neighbouring minimum: refine the better one
            T, converged, reason, iterations, history2, _ = refine_pose(P, target, probe.T_ct_from_cloud, cfg, threads=threads, rng=rng)
            history += history2
        timings["probe"] = time.perf_counter() - t0
        memo["best"], memo["judged"] = best, (T, converged, reason, iterations, list(history), probe)
    polish_memo = memo.setdefault("polished", {})
    t0 = time.perf_counter()
    # the alternatives get the same polish as the best before the margin is taken: a start that
    # was stopped short of its basin's floor is no alternative, one that settles > assess_distinct_mm
    # away is one (and stays one: nothing later resets the margin)
    ref = P_ref[:: max(1, len(P_ref) // 256)]
    alternatives = []
    polished = 0
    for _, out in refined[1:]:
        d = sv.apply(out.T, ref) - sv.apply(T, ref)
        if np.sqrt(np.mean(np.sum(d * d, axis=1))) <= cfg.assess_distinct_mm:
            continue
        if polished < cfg.assess_polish_alternatives:
            polished += 1
            if id(out) not in polish_memo:
                polish_memo[id(out)] = (out, run_icp(P_ref, target, out.T, fine_options(cfg, out.T, threads)).T)
            alternatives.append(polish_memo[id(out)][1])
        else:  # unpolished: its fit can only improve, so it only makes the margin more cautious
            alternatives.append(out.T)
    v = assess_pose(P_ref, T, target, cfg, space=space, cameras=C, alternatives=alternatives + probe.alternatives,
                    converged=converged, reason=reason, noise_cloud=noise, threads=threads)
    timings["assess"] = time.perf_counter() - t0
    return T, v, (converged, reason, iterations, best.history + history)
