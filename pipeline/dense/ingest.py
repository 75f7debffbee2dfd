"""The dense stage on an existing COLMAP workspace (``endorecon run --colmap DIR``).

Preference: the workspace's ``fused.ply`` (taken as the fused cloud, then cleaned and meshed like
ours), else its depth maps (``stereo/depth_maps``, fused with this stage's geometric consistency
check, so a user's own learned depth is filtered the same way as ours), else the torch plane sweep
on its images.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.dense.config import DenseConfig
from pipeline.dense.workspace import (
    ColmapWorkspace,
    check_dense_inputs,
    depth_map_path,
    is_pinhole,
    missing_images,
    read_model,
    undistorted,
)
from pipeline.errors import InputError, StageFailed
from pipeline.log import get_logger

log = get_logger(__name__)


@dataclass
class CameraView:
    """A registered camera without its image (enough for normal orientation and the summary)."""

    name: str
    center: np.ndarray
    shape: tuple[int, int]


@dataclass
class Cameras:
    views: list[CameraView]


def _cameras(rec, max_size_px: int) -> tuple[Cameras, float]:
    """Camera centres and (H, W) at working size, plus fx at working size of the first camera."""
    views = []
    fx = None
    for i in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        img = rec.image(i)
        cam = rec.cameras[img.camera_id]
        s = min(1.0, max_size_px / max(cam.width, cam.height)) if max_size_px > 0 else 1.0
        M = np.asarray(img.cam_from_world().matrix())
        views.append(CameraView(Path(img.name).stem, -M[:3, :3].T @ M[:3, 3],
                                (int(round(cam.height * s)), int(round(cam.width * s)))))
        if fx is None:
            fx = float(np.asarray(cam.calibration_matrix())[0, 0]) * s
    return Cameras(views), float(fx)


def read_fusion_visibility(path: Path, n: int) -> np.ndarray | None:
    """Views per point from COLMAP's ``fused.ply.vis`` (uint64 count, then per point a uint32
    count and that many uint32 image indices); None when absent or not matching ``n`` points."""
    if not path.is_file():
        return None
    raw = np.fromfile(path, dtype="<u4")
    if len(raw) < 2 or int(raw[0]) + (int(raw[1]) << 32) != n:
        return None
    out = np.empty(n, np.int32)
    k = 2
    for i in range(n):
        if k >= len(raw):
            return None
        out[i] = raw[k]
        k += 1 + int(raw[k])
    return out


def fused_from_ply(ws: ColmapWorkspace, rec, cfg: DenseConfig, timings: dict):
    """The workspace's ``fused.ply`` as (FusedPoints, Cameras, stats)."""
    from pipeline.dense.mvs import FusedPoints
    from pipeline.io.ply import read_ply
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    hint = "; remove it to fuse the depth maps or run the plane sweep instead"
    try:  # our reader: Open3D reads a truncated PLY as garbage points
        ply = read_ply(ws.fused_ply)
    except InputError as exc:
        raise InputError(f"{exc}{hint}") from None
    n = len(ply.vertices)
    if n == 0:
        raise InputError(f"{ws.fused_ply} holds no points{hint}")
    xyz = ply.vertices
    rgb = ply.colors.astype(np.uint8) if ply.colors is not None else np.full((n, 3), 128, np.uint8)
    nrm = ply.normals.astype(np.float64) if ply.normals is not None else np.zeros((n, 3))
    vis = read_fusion_visibility(Path(str(ws.fused_ply) + ".vis"), n)
    fused = FusedPoints(xyz, rgb, nrm, vis if vis is not None else np.zeros(n, np.int32), np.full(n, np.nan))
    cams, fx = _cameras(rec, cfg.max_image_size_px)
    dcam, _ = cKDTree(np.array([v.center for v in cams.views])).query(xyz)
    timings["load_s"] = time.perf_counter() - t0
    stats = {"num_depth_pixels": n, "median_depth": float(np.median(dcam)), "fx_work": fx,
             "input": str(ws.fused_ply), "views": []}
    return fused, cams, stats


def fused_from_depth_maps(ws: ColmapWorkspace, rec, cfg: DenseConfig, timings: dict, device, out_dir: Path):
    """Fuse the workspace's depth maps with this stage's consistency check -> (FusedPoints, model, stats).

    Each map reduced to its consistent pixels goes to ``out_dir/depth_maps/<view>.geometric.bin``."""
    import cv2
    import torch

    from pipeline.dense.colmap_io import read_colmap_array, write_colmap_array
    from pipeline.dense.mvs import fuse
    from pipeline.dense.views import load_model, select_sources

    if ws.images_dir is None:
        raise InputError(f"COLMAP workspace {ws.root}: depth maps but no images/ folder (needed for colours and sizes)")
    t0 = time.perf_counter()
    model = load_model(ws.model_dir, None, cfg.max_image_size_px, images_dir=ws.images_dir)
    by_stem = {Path(rec.image(i).name).stem: rec.image(i).name for i in rec.reg_image_ids()}
    depths, per_view = [], []
    for v in model.views:
        path = depth_map_path(ws, by_stem[v.name])
        h, w = v.shape
        if not path.is_file():
            log.warning("dense: no depth map %s; view %s contributes no points", path, v.name)
            d = np.zeros((h, w), np.float32)
        else:
            d = read_colmap_array(path)
            if d.ndim != 2:
                raise InputError(f"{path}: {d.shape[2]} channels; a depth map has one")
            if d.shape != (h, w):
                d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)  # depths are not averaged across edges
            d = np.where(np.isfinite(d) & (d > 0) & v.mask, d, 0).astype(np.float32)
        depths.append(torch.from_numpy(d).to(device))
        per_view.append({"name": v.name, "valid": int((d > 0).sum()), "valid_fov": int(v.mask.sum())})
    timings["load_s"] = time.perf_counter() - t0
    valid_px = sum(p["valid"] for p in per_view)
    if valid_px == 0:
        raise StageFailed("dense", f"every depth map in {ws.depth_dir} is empty (or none matches an image of "
                                   f"{ws.model_dir})")
    neighbours = select_sources(model, cfg.num_consistency_views, cfg.min_tri_angle_deg * 0.5, cfg.num_wide_sources)
    t0 = time.perf_counter()
    (Path(out_dir) / "depth_maps").mkdir(parents=True, exist_ok=True)

    def accepted_out(r, d):
        write_colmap_array(Path(out_dir) / "depth_maps" / f"{model.views[r].name}.geometric.bin", d.cpu().numpy())

    with torch.inference_mode():
        fused = fuse(model, depths, neighbours, cfg.min_consistent_views, cfg.max_reproj_error_px,
                     cfg.max_rel_depth_diff, device, accepted_out=accepted_out)
    timings["fusion_s"] = time.perf_counter() - t0
    from pipeline.dense.stage import add_acceptance

    add_acceptance(per_view, fused)
    stats = {"views": per_view, "num_depth_pixels": valid_px, "input": str(ws.depth_dir),
             "median_depth": float(np.median(np.concatenate([d[d > 0].cpu().numpy() for d in depths if (d > 0).any()]))),
             "fx_work": float(model.views[0].K[0, 0])}
    return fused, model, stats


def workspace_depth_and_fuse(cfg: DenseConfig, ws: ColmapWorkspace, out_dir: Path, timings: dict, device) -> tuple:
    """(FusedPoints, cameras/model, stats, what was used) from a COLMAP workspace."""
    from pipeline.dense.stage import torch_depth_and_fuse

    check_dense_inputs(ws)
    rec = read_model(ws)
    if ws.fused_ply is not None:
        log.info("dense: using the workspace's fused cloud %s", ws.fused_ply)
        return (*fused_from_ply(ws, rec, cfg, timings), "colmap_fused_ply")
    if ws.images_dir is not None:
        missing = missing_images(ws, rec)
        if missing:
            raise InputError(f"COLMAP workspace {ws.root}: {len(missing)} image(s) of the model are not in "
                             f"{ws.images_dir} (e.g. {missing[0]}); put the model's images there")
    if ws.depth_dir is not None:
        if not is_pinhole(rec):
            raise InputError(f"COLMAP model {ws.model_dir}: depth maps with a distorted camera; pass the dense "
                             "workspace of 'colmap image_undistorter' (its sparse/ is PINHOLE)")
        log.info("dense: fusing the workspace's %s depth maps in %s", ws.depth_kind, ws.depth_dir)
        return (*fused_from_depth_maps(ws, rec, cfg, timings, device, out_dir), f"colmap_depth_maps_{ws.depth_kind}")
    if not is_pinhole(rec):
        ws = undistorted(ws, rec, out_dir / "undistorted")
    log.info("dense: plane sweep on the workspace's images in %s", ws.images_dir)
    return (*torch_depth_and_fuse(cfg, ws.model_dir, timings, out_dir=out_dir, images_dir=ws.images_dir), "torch")
