"""Probe the weak directions of a fit: the neighbouring minima a refinement cannot see.

A tube with rings, a taper or a slow bend has a chain of local minima along its weakest
directions (one ring over, the scale a few percent off to follow the taper): an ICP that
settled in one of them is at a minimum of the fit, its residuals look like noise, and no
search start may have landed in the next one. From the refined pose, starts displaced along the
weakest eigen-directions of the point-to-plane information matrix (rotation, translation and
scale about the centroid, the displacement given as RMS over the points) are refined with the
same fine ICP. A start that settles in a minimum better by the verdict's margin takes over (the
refinement was stuck);
every distinct minimum found is an alternative for the verdict's margin, so a view whose
neighbouring minima fit about as well is called ambiguous instead of a success.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.register import solvers as sv
from pipeline.register.assess import information_matrix


@dataclass
class ProbeResult:
    """What probing the weak directions found."""

    T_ct_from_cloud: np.ndarray
    """The pose after probing (the input, or a better minimum found)."""
    alternatives: list = field(default_factory=list)
    """Distinct minima (4x4) found, for the margin."""
    moves: int = 0
    """How often a probe found a better minimum and took over."""
    probes: int = 0
    """Fine ICP runs made."""


def weak_directions(points_mm: np.ndarray, normals: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, float]:
    """(``k`` weakest eigenvectors as columns (7,k), centroid (3,), RMS radius) of the 7x7
    point-to-plane information matrix; parameters (rotation rad, translation / radius,
    log-scale) about the centroid, as :func:`pipeline.register.assess.information_eig_ratio`."""
    M, c, r = information_matrix(points_mm, normals)
    _, E = np.linalg.eigh(M)
    return E[:, :k], c, r


def displaced(T: np.ndarray, theta: np.ndarray, centre_mm: np.ndarray, radius_mm: float) -> np.ndarray:
    """``T`` followed by the CT-frame similarity of parameters ``theta`` (rotation rad,
    translation / radius, log-scale) about ``centre_mm``."""
    D = np.eye(4)
    D[:3, :3] = np.exp(theta[6]) * sv.rodrigues(theta[:3])
    D[:3, 3] = centre_mm - D[:3, :3] @ centre_mm + theta[3:6] * radius_mm
    return D @ T


def step_along(T: np.ndarray, e: np.ndarray, step_mm: float, centre_mm: np.ndarray, radius_mm: float,
               points: np.ndarray) -> np.ndarray:
    """``T`` displaced along parameter direction ``e`` so that ``points`` (cloud units) move by
    ``step_mm`` RMS (linear guess, then two secant corrections: a large rotation moves them less)."""
    def moved(a):
        return rms_displacement_mm(displaced(T, e * a, centre_mm, radius_mm), T, points)

    a = step_mm / max(moved(1e-3) / 1e-3, 1e-12)
    for _ in range(2):
        m = moved(abs(a))
        if m <= 0:
            break
        a *= step_mm / m
    return displaced(T, e * a, centre_mm, radius_mm)


def rms_displacement_mm(T_a: np.ndarray, T_b: np.ndarray, points: np.ndarray) -> float:
    d = sv.apply(T_a, points) - sv.apply(T_b, points)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def probe_weak_modes(points: np.ndarray, T: np.ndarray, target, cfg, score, refine) -> ProbeResult:
    """Probe ``cfg.probe_modes`` weakest directions at ``cfg.probe_steps_mm`` (both signs).

    Args:
        points: the refinement's points (cloud units).
        T: the refined ``T_ct_from_cloud``.
        score: ``T -> (fit score, inlier points in CT mm, their CT normals)``; higher is better.
        refine: ``T -> T``, the fine ICP used for the pose itself.
    """
    P = np.asarray(points, np.float64)
    ref = P[:: max(1, len(P) // 256)]
    out = ProbeResult(T_ct_from_cloud=T)
    if cfg.probe_modes <= 0 or not cfg.probe_steps_mm:
        return out
    best_score, X, N = score(T)
    found: list[tuple[float, np.ndarray]] = []
    for round_ in range(cfg.probe_max_moves + 1):
        if len(X) < 7:
            break
        E, c, r = weak_directions(X, N, cfg.probe_modes)
        round_best = None
        for j in range(E.shape[1]):
            for step in cfg.probe_steps_mm:
                for sign in (1.0, -1.0):
                    Tp = refine(step_along(out.T_ct_from_cloud, sign * E[:, j], step, c, r, ref))
                    out.probes += 1
                    if rms_displacement_mm(Tp, out.T_ct_from_cloud, ref) <= cfg.assess_distinct_mm:
                        continue  # back in the same minimum
                    s, Xp, Np = score(Tp)
                    found.append((s, Tp))
                    # only a clearly better minimum takes over (one that would pass the margin
                    # against the current): among equals the pose stays nearest its start (a prior)
                    if (s - best_score) >= cfg.assess_min_margin * max(s, 1e-300) and (round_best is None or s > round_best[0]):
                        round_best = (s, Tp, Xp, Np)
        if round_best is None or round_ == cfg.probe_max_moves:  # the last round only collects alternatives
            break
        best_score, out.T_ct_from_cloud, X, N = round_best
        out.moves += 1
    out.alternatives = [Tp for _, Tp in found if rms_displacement_mm(Tp, out.T_ct_from_cloud, ref) > cfg.assess_distinct_mm]
    return out
