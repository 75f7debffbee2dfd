"""The ICP driver: owns the loop, the termination test and the per-iteration record.

Correspondences and weights come from :mod:`pipeline.register.matching`, the transform update
from :mod:`pipeline.register.solvers`, the closest points from the tree (``pipeline.spatial``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from pipeline.register import matching as mt
from pipeline.register import solvers as sv

if TYPE_CHECKING:
    from pipeline.register.config import RegisterConfig


@dataclass
class IcpOptions:
    """Options of one ICP run."""

    iterations: int = 30
    metric: str = "point_to_point"
    """'point_to_point' (Umeyama) or 'point_to_plane' (linearised)."""
    weighting: str = "trim"
    """'trim' (keep ``trim_fraction``) or 'sigma' (``inlier_sigma`` robust sigmas)."""
    trim_fraction: float = 0.7
    inlier_sigma: float = 3.0
    max_distance_mm: float = 0.0
    with_scale: bool = True
    scale_bounds: tuple[float, float] = (0.0, np.inf)
    """Clamp of the scale (CT mm per cloud unit) after each step."""
    rotation_tol_deg: float = 1e-3
    translation_tol: float = 1e-5
    """Convergence when the cloud's points move less than this fraction of its RMS radius."""
    stall_window: int = 10
    stall_fraction: float = 0.05
    """Also converged ('stalled') when over the last ``stall_window`` iterations the points moved
    (RMS, CT mm) less than this fraction of the RMS residual *and* less than half the path they
    travelled step by step: the transform only jitters back and forth as matches switch, far
    below what the data can resolve (a slow but steady drift is not a stall)."""
    threads: int | None = None
    stage: str = ""


@dataclass
class IcpOutcome:
    """Result of one ICP run."""

    T: np.ndarray
    iterations: int
    converged: bool
    reason: str
    matches: mt.Matches | None
    rms_mm: float
    inlier_fraction: float
    trimmed_rms_mm: float
    history: list[dict] = field(default_factory=list)


def _step(x: np.ndarray, m: mt.Matches, opts: IcpOptions) -> np.ndarray:
    w = m.weights
    keep = w > 0
    if opts.metric == "point_to_plane":
        return sv.point_to_plane_step(x[keep], m.closest[keep], m.normals[keep], w[keep], with_scale=opts.with_scale)
    return sv.umeyama(x[keep], m.closest[keep], w[keep], with_scale=opts.with_scale)


def run_icp(
    points: np.ndarray,
    target: mt.Target,
    T0: np.ndarray,
    opts: IcpOptions,
    *,
    hints: np.ndarray | None = None,
    callback: Callable[[dict], None] | None = None,
) -> IcpOutcome:
    """Similarity ICP of ``points`` (cloud units) onto ``target`` starting from ``T0``.

    Each iteration: transform, match (hinted by the previous iteration's faces), weight, solve
    for an increment, compose, clamp the scale, test convergence on the change of the
    transform (rotation angle and the RMS motion of the points relative to their RMS radius).

    Returns:
        :class:`IcpOutcome` with the final transform, the last matches (evaluated at the final
        transform) and a history of dicts ``{iteration, stage, scale, rms_mm,
        inlier_fraction, delta_rotation_deg, delta_translation_mm}``.
    """
    P = np.asarray(points, dtype=np.float64)
    T = np.array(T0, dtype=np.float64)
    centre = P.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((P - centre) ** 2, axis=1)))) or 1.0
    history: list[dict] = []
    converged, reason = False, "max_iterations"
    it = 0
    stall = _Stall(P, T, opts)
    for it in range(1, opts.iterations + 1):
        x = sv.apply(T, P)
        m, keep, rms = _matched(target, x, hints, opts)
        hints = m.faces
        scale_now = float(np.cbrt(np.linalg.det(T[:3, :3])))
        if keep.sum() < 6:
            reason = "too_few_matches"
            break
        try:
            dT = _step(x, m, opts)
        except (ValueError, np.linalg.LinAlgError):
            reason = "degenerate"
            break
        T_new = _clamp_scale(dT @ T, centre, opts.scale_bounds)
        size_mm = radius * scale_now
        d_rot, d_trans = _change(T, T_new, centre, radius, scale_now)
        T = T_new
        rec = {
            "iteration": it,
            "stage": opts.stage,
            "scale": float(np.cbrt(np.linalg.det(T[:3, :3]))),
            "rms_mm": rms,
            "inlier_fraction": float(keep.mean()),
            "delta_rotation_deg": float(d_rot),
            "delta_translation_mm": d_trans,
        }
        history.append(rec)
        if callback is not None:
            callback(rec)
        if d_rot < opts.rotation_tol_deg and d_trans < opts.translation_tol * size_mm:
            converged, reason = True, "converged"
            break
        if stall.stalled(T, rms):
            converged, reason = True, "stalled"
            break
    # evaluate at the final transform
    m, keep, rms = _matched(target, sv.apply(T, P), hints, opts)
    return IcpOutcome(
        T=T,
        iterations=it,
        converged=converged,
        reason=reason,
        matches=m,
        rms_mm=rms,
        inlier_fraction=float(keep.mean()),
        trimmed_rms_mm=mt.trimmed_rms(m.distances, opts.trim_fraction),
        history=history,
    )


def _matched(target: mt.Target, x: np.ndarray, hints: np.ndarray | None, opts: IcpOptions):
    """(matches of ``x`` weighted by ``opts.weighting``, their kept mask, RMS of the kept)."""
    m = mt.compute_matches(target, x, hints, opts.threads)
    if opts.weighting == "sigma":
        mt.filter_sigma(m, opts.inlier_sigma, opts.max_distance_mm)
    else:
        mt.filter_trimmed(m, opts.trim_fraction)
    keep = m.weights > 0
    return m, keep, float(np.sqrt(np.mean(m.distances[keep] ** 2))) if keep.any() else np.inf


def _clamp_scale(T_new: np.ndarray, centre: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """``T_new`` with its scale clamped to ``bounds``, the centroid of the points kept where
    the step put it."""
    s_new, R_new, t_new = sv.decompose_similarity(T_new)
    lo, hi = bounds
    if lo <= s_new <= hi:
        return T_new
    s_clamped = float(np.clip(s_new, lo, hi))
    moved = s_new * R_new @ centre + t_new
    return sv.make_similarity(s_clamped, R_new, moved - s_clamped * R_new @ centre)


def _change(T: np.ndarray, T_new: np.ndarray, centre: np.ndarray, radius: float, scale: float) -> tuple[float, float]:
    """(rotation angle in degrees, motion in mm: of the centroid and of the scale at the cloud's
    RMS ``radius`` (cloud units) at ``T``'s ``scale``) from ``T`` to ``T_new``."""
    dR = T_new[:3, :3] @ np.linalg.inv(T[:3, :3])
    s_d = np.cbrt(np.linalg.det(dR))
    d_rot = sv.rotation_angle_deg(dR / s_d)
    d_move = float(np.linalg.norm(sv.apply(T_new, centre[None])[0] - sv.apply(T, centre[None])[0]))
    return d_rot, float(np.hypot(d_move, abs(s_d - 1.0) * radius * scale))


class _Stall:
    """Stall test: over the last ``opts.stall_window`` iterations the points moved on net less
    than ``opts.stall_fraction`` of the RMS and less than half the path they travelled (the ICP
    oscillates or creeps instead of converging)."""

    def __init__(self, P: np.ndarray, T: np.ndarray, opts: IcpOptions):
        self.probe = P[:: max(1, len(P) // 256)]  # points on which the net motion is measured
        self.past_T = [T.copy()]
        self.step_len: list[float] = []
        self.opts = opts

    def _moved(self, A: np.ndarray, B: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((sv.apply(A, self.probe) - sv.apply(B, self.probe)) ** 2, axis=1))))

    def stalled(self, T: np.ndarray, rms: float) -> bool:
        self.step_len.append(self._moved(T, self.past_T[-1]))
        self.past_T.append(T.copy())
        w = self.opts.stall_window
        if w <= 0 or len(self.past_T) <= w:
            return False
        net = self._moved(T, self.past_T[-w - 1])
        return net < self.opts.stall_fraction * rms and net < 0.5 * sum(self.step_len[-w:])


def fine_options(cfg: "RegisterConfig", T_start: np.ndarray, threads: int | None) -> IcpOptions:
    """The fine stage's robust point-to-plane ICP, its scale kept within 2x of ``T_start``'s
    (the fine stage polishes: a scale that runs away is a collapse into a wrong basin)."""
    s0 = float(np.cbrt(np.linalg.det(T_start[:3, :3])))
    return IcpOptions(
        iterations=cfg.max_iterations,
        metric=cfg.method,
        weighting="sigma",
        inlier_sigma=cfg.inlier_sigma,
        max_distance_mm=cfg.max_distance_mm,
        with_scale=cfg.estimate_scale,
        rotation_tol_deg=cfg.rotation_tol_deg,
        translation_tol=cfg.translation_tol,
        threads=threads,
        stage="fine",
        scale_bounds=(s0 / 2, s0 * 2),
    )
