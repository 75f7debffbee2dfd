"""What a user looks at on real video without CT: the reconstruction of each SfM fragment.

Per fragment (``sfm/fragments/<k>/`` as listed in ``sfm.json``; the main model alone when the
sfm stage kept one): the camera path coloured by each frame's reprojection error, the track
lengths, a strip of frames beside their accepted depth maps (``dense/depth_maps/<frame>.geometric.bin``), the share
of each frame's field of view with depth that passed the consistency check, and the fused
points' confidence (``num_views``, ``tri_angle_deg`` scalars of ``cloud.ply``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io_utils import read_json
from pipeline.log import get_logger

log = get_logger(__name__)


@dataclass
class RunDirs:
    """Stage folders of a run that the no-CT report reads (any may be absent)."""

    frames: Path | None = None
    sfm: Path | None = None
    dense: Path | None = None


@dataclass
class FragmentStats:
    """One SfM fragment's figures."""

    id: int
    model_dir: Path
    dense_dir: Path | None
    names: list[str]
    centres: np.ndarray
    """(K, 3) camera centres (SfM units of that fragment), in ``names`` order."""
    reproj_px: np.ndarray
    """(K,) mean reprojection error of each frame's observations (pixels)."""
    track_lengths: np.ndarray
    """(P,) views per sparse point."""
    accepted: dict[str, float]
    """frame -> share of its field of view with accepted depth (from ``dense.json``)."""
    dense_points: int | None = None
    """Points of the fragment's dense cloud (``dense.json``), None without one."""
    dense_failure: str | None = None
    """Why the dense stage made no cloud for this fragment (its ``dense.json["fragments"]`` entry)."""

    def summary(self) -> dict:
        acc = list(self.accepted.values())
        return {
            "id": self.id,
            "frames": len(self.names),
            "points": int(len(self.track_lengths)),
            "mean_reprojection_error_px": float(np.mean(self.reproj_px)) if len(self.reproj_px) else None,
            "max_frame_reprojection_error_px": float(np.max(self.reproj_px)) if len(self.reproj_px) else None,
            "mean_track_length": float(np.mean(self.track_lengths)) if len(self.track_lengths) else None,
            "median_track_length": float(np.median(self.track_lengths)) if len(self.track_lengths) else None,
            "dense": str(self.dense_dir) if self.dense_dir else None,
            "dense_points": self.dense_points,
            **({"dense_failure": self.dense_failure} if self.dense_failure else {}),
            "accepted_depth_fraction_median": float(np.median(acc)) if acc else None,
            "accepted_depth_fraction_min": float(np.min(acc)) if acc else None,
        }


def _model_stats(model_dir: Path) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(names, centres, per-frame mean reprojection error px, track lengths) of a COLMAP model."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    names, centres, errs = [], [], []
    for i in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        img = rec.image(i)
        M = np.asarray(img.cam_from_world().matrix())
        obs = [(p.xy, xyz[p.point3D_id]) for p in img.points2D if p.has_point3D() and p.point3D_id in xyz]
        e = np.nan
        if obs:
            uv = np.array([o[0] for o in obs], np.float64)
            X = np.array([o[1] for o in obs], np.float64)
            Xc = X @ M[:, :3].T + M[:, 3]
            proj = np.asarray(rec.cameras[img.camera_id].img_from_cam(Xc, check_cheirality=False), np.float64)
            e = float(np.mean(np.linalg.norm(proj - uv, axis=1)))
        names.append(Path(img.name).stem)
        centres.append(-M[:, :3].T @ M[:, 3])
        errs.append(e)
    tl = np.array([p.track.length() for p in rec.points3D.values()], np.int64)
    return names, np.asarray(centres, np.float64).reshape(-1, 3), np.asarray(errs, np.float64), tl


def _accepted(dense_dir: Path | None) -> tuple[dict[str, float], int | None]:
    """(frame -> accepted share of its field of view, points of the dense cloud) from ``dense.json``."""
    if dense_dir is None or not (dense_dir / "dense.json").is_file():
        return {}, None
    info = read_json(dense_dir / "dense.json")
    views = info.get("views") or []
    n = info.get("num_points")
    return {v["name"]: float(v["accepted_fraction"]) for v in views if "accepted_fraction" in v}, \
        (int(n) if n is not None else None)


def fragments(dirs: RunDirs) -> list[FragmentStats]:
    """The fragments of the run: ``sfm.json["fragments"]`` if the sfm stage wrote them, else the main model.

    The main dense folder belongs to the largest fragment (the sfm stage's ``model/``); another
    fragment has dense results where ``dense/fragments/<k>/`` exists.
    """
    if dirs.sfm is None or not (dirs.sfm / "model").is_dir():
        return []
    info = read_json(dirs.sfm / "sfm.json") if (dirs.sfm / "sfm.json").is_file() else {}
    listed = [f for f in (info.get("fragments") or []) if (dirs.sfm / f.get("path", "") / "model").is_dir()]
    out = []
    if not listed:
        names, c, e, tl = _model_stats(dirs.sfm / "model")
        return [FragmentStats(0, dirs.sfm / "model", dirs.dense, names, c, e, tl, *_accepted(dirs.dense))]
    main = max(range(len(listed)), key=lambda k: (listed[k].get("registered", 0), -k))
    dense_info = read_json(dirs.dense / "dense.json") if dirs.dense and (dirs.dense / "dense.json").is_file() else {}
    failed = {int(f["id"]): f.get("reason", "failed") for f in dense_info.get("fragments") or []
              if f.get("status") == "failed"}
    for k, f in enumerate(listed):
        fid = int(f.get("id", k))
        model = dirs.sfm / f["path"] / "model"
        dense = dirs.dense if k == main else (dirs.dense / "fragments" / str(fid) if dirs.dense else None)
        if dense is not None and not (dense / "dense.json").is_file():
            dense = None
        names, c, e, tl = _model_stats(model)
        out.append(FragmentStats(fid, model, dense, names, c, e, tl, *_accepted(dense), failed.get(fid)))
    return out


def _turbo_depth(d: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) float RGB of a depth map: turbo over its 2-98 % range (near = red), black where none."""
    import matplotlib

    ok = d > 0
    rgb = np.zeros(d.shape + (3,))
    if ok.any():
        lo, hi = np.percentile(d[ok], [2, 98])
        t = np.clip((d - lo) / max(hi - lo, 1e-12), 0, 1)
        rgb = matplotlib.colormaps["turbo"](1 - t)[..., :3]
        rgb[~ok] = 0
    rgb[~mask] = 0.25  # outside the field of view: grey, so black reads as "no accepted depth"
    return rgb


def depth_strip(path: Path, frag: FragmentStats, frames_dir: Path, max_frames: int) -> Path | None:
    """Frames (top) above their depth maps (bottom), ``max_frames`` spread over the fragment."""
    import cv2

    from pipeline.dense.colmap_io import read_colmap_array
    from pipeline.io_utils import atomic_path
    from pipeline.report.render import _plt

    if frag.dense_dir is None or not (frag.dense_dir / "depth_maps").is_dir():
        return None
    have = [n for n in frag.names if (frag.dense_dir / "depth_maps" / f"{n}.geometric.bin").is_file()
            and (frames_dir / "images" / f"{n}.png").is_file()]
    if not have:
        return None
    pick = [have[i] for i in np.unique(np.linspace(0, len(have) - 1, min(max_frames, len(have))).round().astype(int))]
    plt = _plt()
    fig, axes = plt.subplots(2, len(pick), figsize=(2.2 * len(pick), 4.4), squeeze=False)
    for j, n in enumerate(pick):
        d = read_colmap_array(frag.dense_dir / "depth_maps" / f"{n}.geometric.bin")
        img = cv2.cvtColor(cv2.imread(str(frames_dir / "images" / f"{n}.png")), cv2.COLOR_BGR2RGB)
        img = cv2.resize(img, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_AREA)
        mpath = frames_dir / "masks" / f"{n}.png"
        m = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE) if mpath.is_file() else None
        m = np.ones(d.shape, bool) if m is None else cv2.resize(m, (d.shape[1], d.shape[0])) > 127
        axes[0, j].imshow(img)
        acc = frag.accepted.get(n)
        axes[0, j].set_title(n + (f"\n{100 * acc:.0f} % accepted" if acc is not None else ""), fontsize=8)
        axes[1, j].imshow(_turbo_depth(d, m))
        for a in axes[:, j]:
            a.set_xticks([])
            a.set_yticks([])
    axes[1, 0].set_ylabel("depth (red near)", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path


def fragment_plots(path: Path, frag: FragmentStats) -> Path:
    """Camera path (two projections, coloured by reprojection error), track lengths, accepted depth per frame."""
    from pipeline.io_utils import atomic_path
    from pipeline.report.render import _plt

    plt = _plt()
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.6))
    c = frag.centres
    if len(c) >= 2:
        _, _, vt = np.linalg.svd(c - c.mean(0), full_matrices=False)
        p = (c - c.mean(0)) @ vt[:3].T if len(vt) >= 3 else np.column_stack([c - c.mean(0)])
    else:
        p = np.zeros((len(c), 3))
    for a, (i, j) in zip(ax[:2], ((0, 1), (0, 2)), strict=True):
        a.plot(p[:, i], p[:, j], "-", color="0.6", lw=0.8)
        sc = a.scatter(p[:, i], p[:, j], c=frag.reproj_px, cmap="viridis", s=14)
        a.set_aspect("equal", adjustable="datalim")
        a.set_xlabel(f"principal axis {i + 1} (SfM units)")
        a.set_ylabel(f"principal axis {j + 1}")
    fig.colorbar(sc, ax=ax[1], label="reprojection error (px)")
    ax[0].set_title(f"fragment {frag.id}: camera path, {len(c)} frames")
    if len(frag.track_lengths):
        ax[2].hist(frag.track_lengths, bins=np.arange(1.5, max(frag.track_lengths.max(), 3) + 1.5), color="tab:blue")
    ax[2].set_xlabel("track length (views per sparse point)")
    ax[2].set_ylabel("points")
    ax[2].set_title(f"mean track length {np.mean(frag.track_lengths):.2f}" if len(frag.track_lengths) else "no points")
    if frag.accepted:
        ks = [n for n in frag.names if n in frag.accepted]
        ax[3].bar(range(len(ks)), [100 * frag.accepted[n] for n in ks], color="tab:green")
        ax[3].set_ylim(0, 100)
        ax[3].set_title(f"accepted depth, median {100 * np.median(list(frag.accepted.values())):.0f} % of the view")
    else:
        ax[3].set_title("dense reconstruction failed (see metrics)" if frag.dense_failure
                        else "no dense depth for this fragment")
    ax[3].set_xlabel("frame (in name order)")
    ax[3].set_ylabel("% of field of view")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    return path


def confidence_plot(path: Path, scalars: dict[str, np.ndarray]) -> Path | None:
    """Histograms of the fused points' views per point and triangulation angle."""
    from pipeline.io_utils import atomic_path
    from pipeline.report.render import _plt

    keys = [k for k in ("num_views", "tri_angle_deg") if k in scalars and np.isfinite(scalars[k]).any()]
    if not keys:
        return None
    plt = _plt()
    fig, ax = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.2), squeeze=False)
    for a, k in zip(ax[0], keys, strict=True):
        v = scalars[k][np.isfinite(scalars[k])]
        bins = np.arange(0.5, v.max() + 1.5) if k == "num_views" else 50
        a.hist(v, bins=bins, color="tab:purple")
        a.set_xlabel({"num_views": "depth maps agreeing per point", "tri_angle_deg": "triangulation angle (deg)"}[k])
        a.set_title(f"median {np.median(v):.3g}")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    return path


def reconstruction_panels(out_dir: Path, dirs: RunDirs, cloud_scalars: dict[str, np.ndarray],
                          strip_frames: int = 8) -> tuple[list[tuple[Path, str]], dict]:
    """PNGs (path, caption) and metrics of the fragments and the cloud's confidence."""
    pngs: list[tuple[Path, str]] = []
    frags = fragments(dirs)
    for f in frags:
        pngs.append((fragment_plots(out_dir / f"fragment{f.id}_cameras.png", f),
                     f"fragment {f.id}: camera path coloured by reprojection error, track lengths, accepted depth per frame"))
        if dirs.frames is not None:
            strip = depth_strip(out_dir / f"fragment{f.id}_depth_strip.png", f, dirs.frames, strip_frames)
            if strip is not None:
                pngs.append((strip, f"fragment {f.id}: frames and their accepted depth maps (black: no accepted "
                                    "depth; grey: outside the field of view)"))
    conf = confidence_plot(out_dir / "cloud_confidence.png", cloud_scalars)
    if conf is not None:
        pngs.append((conf, "fused points: agreeing depth maps per point and triangulation angle"))
    metrics = {"fragments": [f.summary() for f in frags]}
    for k in ("num_views", "tri_angle_deg"):
        v = cloud_scalars.get(k)
        if v is not None and np.isfinite(v).any():
            metrics[f"cloud_{k}_median"] = float(np.nanmedian(v))
    return pngs, metrics
