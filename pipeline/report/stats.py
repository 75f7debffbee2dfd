"""Summary statistics and histograms of error maps (plain numpy, no plotting)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def distance_metrics(signed_mm: np.ndarray, inlier_threshold_mm: float) -> dict:
    """Statistics of signed point-to-CT distances (mm).

    ``mean_mm``, ``median_mm``, ``p95_mm``, ``max_mm`` are of the unsigned distance ``|d|``;
    ``rms_mm`` = sqrt(mean(d^2)); ``mean_signed_mm``/``std_signed_mm`` show a bias to one side;
    ``inlier_fraction`` = fraction with ``|d| <= inlier_threshold_mm``.
    """
    d = np.asarray(signed_mm, np.float64).ravel()
    a = np.abs(d)
    if len(d) == 0:
        nan = float("nan")
        return {"n_points": 0, "mean_mm": nan, "median_mm": nan, "rms_mm": nan, "p95_mm": nan, "max_mm": nan,
                "mean_signed_mm": nan, "std_signed_mm": nan, "inlier_fraction": 0.0,
                "inlier_threshold_mm": float(inlier_threshold_mm)}
    return {
        "n_points": int(len(d)),
        "mean_mm": float(a.mean()),
        "median_mm": float(np.median(a)),
        "rms_mm": float(np.sqrt(np.mean(d * d))),
        "p95_mm": float(np.percentile(a, 95)),
        "max_mm": float(a.max()),
        "mean_signed_mm": float(d.mean()),
        "std_signed_mm": float(d.std()),
        "inlier_fraction": float(np.mean(a <= inlier_threshold_mm)),
        "inlier_threshold_mm": float(inlier_threshold_mm),
    }


def coverage_metrics(coverage_mm: np.ndarray, vertex_area_mm2: np.ndarray, threshold_mm: float) -> dict:
    """Share of the CT surface within ``threshold_mm`` of a reconstruction point.

    ``coverage_percent`` is weighted by the area around each vertex (a third of each adjacent
    triangle), ``coverage_vertex_percent`` counts vertices.
    """
    c = np.asarray(coverage_mm, np.float64)
    w = np.asarray(vertex_area_mm2, np.float64)
    covered = c <= threshold_mm
    total = w.sum()
    return {
        "coverage_percent": float(100.0 * w[covered].sum() / total) if total > 0 else 0.0,
        "coverage_vertex_percent": float(100.0 * covered.mean()) if len(c) else 0.0,
        "coverage_threshold_mm": float(threshold_mm),
        "covered_area_mm2": float(w[covered].sum()),
        "ct_area_mm2": float(total),
        "n_ct_vertices": int(len(c)),
    }


@dataclass
class Histogram:
    """Counts per bin; the first and last bins are open (under- and overflow)."""

    lo: np.ndarray
    """(B,) lower bin edges; ``-inf`` for the underflow bin."""
    hi: np.ndarray
    """(B,) upper bin edges; ``+inf`` for the overflow bin."""
    counts: np.ndarray
    """(B,) int64 number of values in ``[lo, hi)`` (the last finite bin includes its upper edge)."""

    @property
    def fractions(self) -> np.ndarray:
        total = self.counts.sum()
        return self.counts / total if total else np.zeros(len(self.counts))

    @property
    def centres(self) -> np.ndarray:
        lo = np.where(np.isfinite(self.lo), self.lo, self.hi)
        return 0.5 * (lo + np.where(np.isfinite(self.hi), self.hi, self.lo))


def histogram(values: np.ndarray, lo: float, hi: float, bin_width: float) -> Histogram:
    """Histogram of ``values`` over ``[lo, hi]`` in bins of ``bin_width`` plus under/overflow bins."""
    v = np.asarray(values, np.float64).ravel()
    nb = max(1, int(round((hi - lo) / bin_width)))
    edges = np.linspace(lo, hi, nb + 1)
    inner, _ = np.histogram(v[(v >= lo) & (v <= hi)], bins=edges)
    counts = np.concatenate([[np.sum(v < lo)], inner, [np.sum(v > hi)]]).astype(np.int64)
    los = np.concatenate([[-np.inf], edges[:-1], [hi]])
    his = np.concatenate([[lo], edges[1:], [np.inf]])
    return Histogram(lo=los, hi=his, counts=counts)


def path_length(centres: np.ndarray) -> float:
    """Length of the polyline through the camera centres."""
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) if len(c) > 1 else 0.0


def cloud_statistics(points: np.ndarray, units: str) -> dict:
    """Size, extent and spacing of a point cloud (``units`` names the length unit in the keys)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    out: dict = {"n_points": int(len(p))}
    if len(p) == 0:
        return out
    ext = p.max(axis=0) - p.min(axis=0)
    out[f"bbox_extent_{units}"] = [float(x) for x in ext]
    if len(p) > 1:
        from scipy.spatial import cKDTree

        rng = np.random.default_rng(0)
        sample = p[rng.choice(len(p), size=min(len(p), 20_000), replace=False)]
        d, _ = cKDTree(p).query(sample, k=2)
        out[f"median_spacing_{units}"] = float(np.median(d[:, 1]))
    return out


def history_series(
    history: list[dict], max_keys: int = 6
) -> tuple[np.ndarray, dict[str, np.ndarray], list[tuple[int, str]]]:
    """Registration history as plottable series.

    Returns ``(step, series, stages)``: the running step index (histories of successive ICP
    stages restart their ``iteration``), every numeric key (NaN where an entry lacks it; at most
    ``max_keys``, in first-seen order, ``iteration`` excluded) and ``(step, name)`` where the
    ``stage`` field changes.
    """
    keys: list[str] = []
    for h in history:
        for k, v in h.items():
            if k != "iteration" and k not in keys and isinstance(v, (int, float)) and not isinstance(v, bool):
                keys.append(k)
    keys = keys[:max_keys]
    series = {k: np.array([float(h[k]) if isinstance(h.get(k), (int, float)) else np.nan for h in history])
              for k in keys}
    stages: list[tuple[int, str]] = []
    for i, h in enumerate(history):
        name = h.get("stage")
        if name is not None and (not stages or stages[-1][1] != str(name)):
            stages.append((i, str(name)))
    return np.arange(len(history)), series, stages


def robust_frame(points: np.ndarray, extra: np.ndarray | None = None, *, quantile: float = 0.005,
                 pad: float = 0.05) -> tuple[np.ndarray, np.ndarray, int]:
    """Axis ranges that frame the bulk of ``points`` (any dimension: 3-D, or projected 2-D): per
    axis the [quantile, 1 - quantile] range, widened by ``pad`` of its size and to hold all of
    ``extra`` (e.g. the camera path).

    A few stray points (a dense cloud keeps some) would otherwise shrink the anatomy to a corner
    of the view. Returns (lo (3,), hi (3,), number of points outside).
    """
    P = np.asarray(points, np.float64)
    P = P[np.all(np.isfinite(P), axis=1)]
    lo, hi = np.quantile(P, quantile, axis=0), np.quantile(P, 1.0 - quantile, axis=0)
    size = np.maximum(hi - lo, 1e-9 * max(1.0, float(np.abs(P).max())))
    lo, hi = lo - pad * size, hi + pad * size
    if extra is not None and len(extra):
        E = np.asarray(extra, np.float64)
        lo, hi = np.minimum(lo, E.min(axis=0)), np.maximum(hi, E.max(axis=0))
    outside = int(np.sum(np.any((P < lo) | (P > hi), axis=1)))
    return lo, hi, outside
