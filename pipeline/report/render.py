"""Off-screen PNG renderings with matplotlib (Agg): no display, no OpenGL.

Meshes and clouds are drawn with an orthographic camera and the painter's algorithm: every
triangle and every point (a small screen-space square) becomes one polygon of a single
``PolyCollection``, sorted far to near, shaded by ``|n . view|`` (two-sided Lambert).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.io_utils import atomic_path
from pipeline.report.stats import robust_frame


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save_png(fig, path: str | os.PathLike) -> Path:
    """Write ``fig`` to ``path`` as a PNG, atomically, and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(path)


def view_directions(points: np.ndarray, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``k`` (view direction, screen-right) pairs from the principal axes of ``points``.

    The long axis runs across the screen; views look along the thinner axes, then obliquely.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) >= 3:
        c = p - p.mean(axis=0)
        _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 20000)], full_matrices=False)
        e1, e2, e3 = vt[0], vt[1], vt[2] if len(vt) > 2 else np.cross(vt[0], vt[1])
    else:
        e1, e2, e3 = np.eye(3)
    cands = [-e3, -e2, e3, e2, -e3 - e2 + 0.7 * e1, -e3 + e2 - 0.7 * e1, -e1, e1]
    out = []
    for d in cands[: max(1, k)]:
        d = d / np.linalg.norm(d)
        r = e1 - np.dot(e1, d) * d
        if np.linalg.norm(r) < 1e-6:
            r = e2 - np.dot(e2, d) * d
        out.append((d, r / np.linalg.norm(r)))
    return out


def _project(x: np.ndarray, d: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = np.cross(r, d)
    return np.stack([x @ r, x @ u], axis=1), x @ d


def _mesh_layer(mesh: tuple[np.ndarray, np.ndarray, np.ndarray], d: np.ndarray, r: np.ndarray):
    """((F,3,2) screen triangles, (F,) depths, (F,3) shaded RGB) and the (N,2) screen vertices of ``mesh``."""
    v, f, rgb = mesh
    xy, z = _project(v, d, r)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nn = np.linalg.norm(n, axis=1)
    shade = 0.35 + 0.65 * np.abs(n @ d) / np.where(nn > 0, nn, 1.0)  # two-sided Lambert
    return (xy[f], z[f].mean(axis=1), np.clip(rgb[f].mean(axis=1) * shade[:, None], 0, 1)), xy


def _point_layer(xy: np.ndarray, z: np.ndarray, rgb: np.ndarray, half_size: float):
    """((P,4,2) screen squares of half-size ``half_size`` around the points, (P,) depths, (P,3) RGB)."""
    h = half_size
    sq = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return xy[:, None, :] + sq[None], z, np.clip(rgb, 0, 1)


def _painter_collection(layers: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
    """One ``PolyCollection`` of every layer's polygons, sorted far to near (painter's algorithm)."""
    from matplotlib.collections import PolyCollection

    # pad triangles to 4 corners (repeat the last) so that all polygons share one array
    P = np.concatenate([p if p.shape[1] == 4 else np.concatenate([p, p[:, -1:]], axis=1) for p, _, _ in layers])
    Z = np.concatenate([z for _, z, _ in layers])
    C = np.concatenate([c for _, _, c in layers])
    order = np.argsort(-Z, kind="stable")  # far first
    return PolyCollection(P[order], facecolors=C[order], edgecolors="none", antialiaseds=False)


def _draw_path(ax, path_points: np.ndarray, d: np.ndarray, r: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Draw the camera centres as a black line (a dot at the first); the screen box widened to them."""
    cxy, _ = _project(np.asarray(path_points, np.float64), d, r)
    ax.plot(cxy[:, 0], cxy[:, 1], "-", color="black", lw=1.5)
    ax.plot(cxy[:1, 0], cxy[:1, 1], "o", color="black", ms=5)
    return np.minimum(lo, cxy.min(axis=0)), np.maximum(hi, cxy.max(axis=0))


def _frame_axes(ax, lo: np.ndarray, hi: np.ndarray, pad: float, title: str) -> None:
    """Show the screen box [lo, hi] widened by ``pad``, at equal scale, without axes, under ``title``."""
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)


def _add_colorbar(fig, colorbar: tuple[str, float, float, str]) -> None:
    """A vertical colour bar of (colormap name, vmin, vmax, label) at the right of ``fig``."""
    import matplotlib.cm as cm
    from matplotlib.colors import Normalize

    cmap, vmin, vmax, label = colorbar
    cax = fig.add_axes([0.86, 0.15, 0.03, 0.7])
    fig.colorbar(cm.ScalarMappable(norm=Normalize(vmin, vmax), cmap=cmap), cax=cax, label=label)


def render_scene(
    path: str | os.PathLike,
    *,
    view: tuple[np.ndarray, np.ndarray],
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    points: tuple[np.ndarray, np.ndarray] | None = None,
    path_points: np.ndarray | None = None,
    colorbar: tuple[str, float, float, str] | None = None,
    title: str = "",
    size_px: int = 900,
    frame_quantile: float = 0.0,
) -> Path:
    """Render one view to a PNG, atomically.

    Args:
        view: (view direction, screen-right direction) from :func:`view_directions`.
        mesh: (vertices (N,3), faces (F,3), vertex RGB (N,3) in [0, 1]).
        points: (points (P,3), RGB (P,3) in [0, 1]).
        path_points: camera centres (K,3) drawn as a line on top.
        colorbar: (matplotlib colormap name, vmin, vmax, label).
        frame_quantile: > 0: frame the points on their [q, 1 - q] screen range (widened by 5 %)
            instead of all of them, so that a few stray points do not shrink the view.
    """
    plt = _plt()
    d, r = view
    layers, all_xy = [], []
    if mesh is not None:
        layer, xy = _mesh_layer(mesh, d, r)
        layers.append(layer)
        all_xy.append(xy)
    with_points = points is not None and len(points[0]) > 0
    if with_points:
        pxy, pz = _project(points[0], d, r)
        if frame_quantile > 0 and len(pxy) > 10:
            all_xy.append(np.array(robust_frame(pxy, quantile=frame_quantile)[:2]))
        else:
            all_xy.append(pxy)
    if not all_xy:
        raise ValueError("nothing to render")
    xy_all = np.concatenate(all_xy)
    lo, hi = xy_all.min(axis=0), xy_all.max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-9))
    if with_points:
        layers.append(_point_layer(pxy, pz, points[1], span / size_px * 1.6))  # point squares of ~3 px
    fig = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
    ax = fig.add_axes([0.02, 0.02, 0.8 if colorbar else 0.96, 0.9])
    ax.add_collection(_painter_collection(layers))
    if path_points is not None and len(path_points) > 1:
        lo, hi = _draw_path(ax, path_points, d, r, lo, hi)
    _frame_axes(ax, lo, hi, 0.03 * span, title)
    if colorbar:
        _add_colorbar(fig, colorbar)
    return _save_png(fig, path)


def colormap_rgb(values: np.ndarray, cmap: str, vmin: float, vmax: float) -> np.ndarray:
    """(N, 3) RGB in [0, 1] of ``values`` through a matplotlib colormap clipped to [vmin, vmax]."""
    import matplotlib

    t = (np.asarray(values, np.float64) - vmin) / max(vmax - vmin, 1e-12)
    return matplotlib.colormaps[cmap](np.clip(t, 0, 1))[:, :3]


def plot_histogram(path: str | os.PathLike, hist, *, xlabel: str, threshold: float | None = None,
                   title: str = "") -> Path:
    """Bar chart of a :class:`pipeline.report.stats.Histogram` (finite bins; open bins in the legend)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=100)
    lo, hi, c = hist.lo[1:-1], hist.hi[1:-1], hist.counts[1:-1]
    ax.bar(lo, c, width=hi - lo, align="edge", color="#3b75af", edgecolor="none")
    if threshold is not None:
        for t in (-threshold, threshold):
            ax.axvline(t, color="#d62728", ls="--", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("points")
    ax.set_title(f"{title}  (below range: {hist.counts[0]}, above range: {hist.counts[-1]})", fontsize=9)
    fig.tight_layout()
    return _save_png(fig, path)


def plot_history(path: str | os.PathLike, history: list[dict]) -> Path | None:
    """One panel per numeric key of the registration history against the step; None if none."""
    from pipeline.report.stats import history_series

    step, series, stages = history_series(history)
    if not series:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(series), 1, figsize=(7, 1.5 * len(series) + 0.6), dpi=100, sharex=True,
                             squeeze=False)
    for ax, (k, y) in zip(axes[:, 0], series.items(), strict=True):
        ax.plot(step, y, "-o", ms=2, color="#3b75af")
        ax.set_ylabel(k, fontsize=7)
        ax.grid(alpha=0.3)
        for i, _name in stages:
            ax.axvline(i - 0.5, color="#888", lw=0.8, ls=":")
    for i, name in stages:
        axes[0, 0].annotate(name, (i, 1.0), xycoords=("data", "axes fraction"), fontsize=7, va="bottom")
    axes[-1, 0].set_xlabel("ICP step (all stages)")
    fig.tight_layout()
    return _save_png(fig, path)
