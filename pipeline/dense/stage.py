"""Dense stage: depth maps, fusion, clean-up and a Poisson surface.

Backends: COLMAP PatchMatch stereo + stereo fusion where ``pycolmap.has_cuda`` (it needs CUDA),
else the torch plane sweep of :mod:`pipeline.dense.mvs` (CPU; the same code runs on CUDA).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.dense.config import DenseConfig
from pipeline.errors import ConfigError, InputError, StageFailed
from pipeline.io_utils import atomic_path, write_json
from pipeline.log import get_logger, progress

if TYPE_CHECKING:  # torch is imported only where the stage runs
    from pipeline.dense.mvs import DepthMap, FusedPoints, PlaneSweep
    from pipeline.dense.stream import DepthStore
    from pipeline.dense.views import SparseModel

log = get_logger(__name__)

PRESETS = {
    "quality": {},
    "fast": {"max_image_size_px": 160, "num_hypotheses": 32, "num_refine_hypotheses": 6, "ncc_window_px": 3, "poisson_depth": 7},
}


@dataclass
class DenseResult:
    """Outputs of the dense stage."""

    cloud_path: Path
    surface_path: Path | None
    summary_path: Path
    backend: str
    num_points: int
    num_raw_points: int
    num_surface_vertices: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)


def resolve(cfg: DenseConfig) -> DenseConfig:
    """``cfg`` with its preset applied ('quality' = the values as given, 'fast' = cheaper
    values for the fields left at their defaults)."""
    if cfg.preset not in PRESETS:
        raise ConfigError(f"dense.preset {cfg.preset!r} unknown; use one of {', '.join(PRESETS)}")
    if cfg.backend not in ("auto", "colmap", "torch"):
        raise ConfigError(f"dense.backend {cfg.backend!r} unknown; use auto, colmap or torch")
    if cfg.depth_median_px not in (0, 3, 5):
        raise ConfigError(f"dense.depth_median_px {cfg.depth_median_px}: use 0 (off), 3 or 5")
    if cfg.num_hypotheses < 3:
        raise ConfigError("dense.num_hypotheses must be at least 3")
    # a preset changes only the fields still at their defaults: explicit settings win
    default = DenseConfig()
    changes = {k: v for k, v in PRESETS[cfg.preset].items() if getattr(cfg, k) == getattr(default, k)}
    return dataclasses.replace(cfg, **changes)


def _torch_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("dense.device is 'cuda' but torch sees no CUDA device; use 'auto' or 'cpu'")
    return torch.device(name)


def _views_and_sources(cfg: DenseConfig, model_dir: Path, frames_dir: Path | None, images_dir: Path | None,
                       masks_dir: Path | None) -> tuple[SparseModel, list[list[int]], list[list[int]]]:
    """(model, source views of each view for the sweep, consistency neighbours of each view)."""
    from pipeline.dense.views import load_model, select_sources

    model = load_model(model_dir, frames_dir, cfg.max_image_size_px, images_dir=images_dir, masks_dir=masks_dir)
    sources = select_sources(model, cfg.num_sources, cfg.min_tri_angle_deg, cfg.num_wide_sources)
    if cfg.num_consistency_views == cfg.num_sources:
        neighbours = sources
    else:
        neighbours = select_sources(model, cfg.num_consistency_views, cfg.min_tri_angle_deg * 0.5, cfg.num_wide_sources)
    return model, sources, neighbours


def _sweep_view(cfg: DenseConfig, sweep: PlaneSweep, r: int, sources_r: list[int], rng: tuple[float, float]) -> DepthMap:
    """Photometric depth map (:class:`~pipeline.dense.mvs.DepthMap`) of view ``r``, median-filtered when asked."""
    dm = sweep.depth(
        r,
        sources_r,
        rng[0],
        rng[1],
        cfg.num_hypotheses,
        cfg.num_refine_hypotheses,
        cfg.refine_range_steps,
        cfg.min_ncc,
        cfg.min_texture,
        cfg.refine_passes,
    )
    if cfg.depth_median_px in (3, 5):
        dm.depth = median_filtered(dm.depth, cfg.depth_median_px)
    return dm


def _sweep_views(cfg: DenseConfig, model: SparseModel, sweep: PlaneSweep, sources: list[list[int]], depths: DepthStore,
                 device) -> tuple[list[dict], list[np.ndarray]]:
    """Plane sweep of every view into ``depths``: (per-view statistics, every 8th valid depth of each view).

    The depth sample gives the median depth without holding the maps.
    """
    import torch

    from pipeline.dense.views import depth_range

    depth_sample = []
    per_view = []
    for r in progress(range(len(model.views)), total=len(model.views), desc="plane sweep"):
        rng = depth_range(model, r, cfg.depth_margin)
        if rng is None or not sources[r]:
            log.warning("dense: view %s has too few sparse points for a depth range; skipped", model.views[r].name)
            depths.put(r, torch.zeros(sweep.h, sweep.w, device=device))
            per_view.append({"name": model.views[r].name, "valid": 0, "valid_fov": int(model.views[r].mask.sum())})
            continue
        dm = _sweep_view(cfg, sweep, r, sources[r], rng)
        depths.put(r, dm.depth)
        depth_sample.append(dm.depth[dm.depth > 0][::8].cpu().numpy())
        per_view.append(
            {
                "name": model.views[r].name,
                "sources": [model.views[s].name for s in sources[r]],
                "depth_range": [float(rng[0]), float(rng[1])],
                "valid": int((dm.depth > 0).sum()),
                "valid_fov": int(model.views[r].mask.sum()),
            }
        )
    return per_view, depth_sample


def _depth_stats(cfg: DenseConfig, model: SparseModel, per_view: list[dict], depth_sample: list[np.ndarray]) -> dict:
    """The stage's statistics of the photometric depth maps; fails the stage when every map is empty."""
    valid_px = sum(v["valid"] for v in per_view)
    if valid_px == 0:
        raise StageFailed(
            "dense",
            f"every depth map is empty ({len(model.views)} views): no pixel reached NCC {cfg.min_ncc}; "
            "the frames may be textureless or the SfM poses wrong (check sfm.json)",
        )
    return {"views": per_view, "num_depth_pixels": valid_px,
            "median_depth": float(np.median(np.concatenate(depth_sample))),
            "fx_work": float(model.views[0].K[0, 0])}


def _geometric(cfg: DenseConfig, sweep: PlaneSweep, depths: DepthStore, sources: list[list[int]],
               neighbours: list[list[int]], per_view: list[dict]) -> None:
    """Geometric passes over the maps of ``depths`` (in place); ``per_view`` keeps the photometric counts."""
    from pipeline.dense.geometric import geometric_passes

    valid = geometric_passes(sweep, depths, sources, neighbours, passes=cfg.geometric_passes, min_ncc=cfg.min_ncc,
                             min_texture=cfg.min_texture, rel_tol=cfg.max_rel_depth_diff,
                             weight=cfg.geometric_weight, max_support=cfg.geometric_max_support,
                             median_px=cfg.depth_median_px, progress=progress)
    for v, k in zip(per_view, valid, strict=True):
        v["valid_photometric"], v["valid"] = v["valid"], k


def _fuse_into_voxels(cfg: DenseConfig, model: SparseModel, depths: DepthStore, neighbours: list[list[int]], device,
                      stats: dict) -> FusedPoints:
    """Consistency filter and fusion of the maps of ``depths``, merged view by view into the cloud's voxel grid."""
    from pipeline.dense.mvs import fuse
    from pipeline.dense.stream import VoxelAccumulator

    sink = VoxelAccumulator(cloud_voxel(cfg, stats))
    fused = fuse(
        model,
        depths,
        neighbours,
        cfg.min_consistent_views,
        cfg.max_reproj_error_px,
        cfg.max_rel_depth_diff,
        device,
        min_angle_deg=cfg.min_fused_angle_deg,
        sink=sink,
        accepted_out=depths.put_accepted,
    )
    stats["num_fused_raw"] = sink.num_added
    return fused


def torch_depth_and_fuse(cfg: DenseConfig, model_dir: Path, timings: dict, *, out_dir: Path,
                         frames_dir: Path | None = None, images_dir: Path | None = None,
                         masks_dir: Path | None = None) -> tuple:
    """Plane sweep per view, consistency filter and fusion; returns (FusedPoints, model, stats).

    Images come from ``images_dir`` (default ``frames_dir/images``), masks likewise. Each depth
    map goes to ``out_dir/depth_maps/<view>.bin`` as soon as it is made and the fusion reads
    them back and merges its points into the cloud's voxel grid view by view, so the memory held
    does not grow with the number of views (see :mod:`pipeline.dense.stream`).
    """
    import torch

    from pipeline.dense.mvs import PlaneSweep
    from pipeline.dense.stream import DepthStore

    torch.set_num_threads(max(1, cfg.num_threads))
    device = _torch_device(cfg.device)
    t0 = time.perf_counter()
    model, sources, neighbours = _views_and_sources(cfg, model_dir, frames_dir, images_dir, masks_dir)
    timings["load_s"] = time.perf_counter() - t0
    sweep = PlaneSweep(model, device, window=cfg.ncc_window_px, num_best=cfg.num_best_sources, coarse_scale=cfg.coarse_scale,
                       highpass_px=cfg.ncc_highpass_px)
    depths = DepthStore(Path(out_dir) / "depth_maps", [v.name for v in model.views], (sweep.h, sweep.w), device)
    t0 = time.perf_counter()
    with torch.inference_mode():
        per_view, depth_sample = _sweep_views(cfg, model, sweep, sources, depths, device)
        timings["depth_s"] = time.perf_counter() - t0
        stats = _depth_stats(cfg, model, per_view, depth_sample)
        if cfg.geometric_passes > 0:
            t0 = time.perf_counter()
            _geometric(cfg, sweep, depths, sources, neighbours, per_view)
            timings["geometric_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        fused = _fuse_into_voxels(cfg, model, depths, neighbours, device, stats)
        timings["fusion_s"] = time.perf_counter() - t0
    add_acceptance(per_view, fused)
    return fused, model, stats


def median_filtered(depth, k: int):
    """``k`` x ``k`` median of a depth map (0 = none), kept only where the map had a depth."""
    import cv2
    import torch

    d = depth.detach().cpu().numpy().astype(np.float32)
    m = cv2.medianBlur(d, k)  # empty neighbours count as 0: a mostly empty window empties the pixel
    return torch.from_numpy(np.where(d > 0, m, 0).astype(np.float32)).to(depth.device)


def add_acceptance(per_view: list[dict], fused) -> None:
    """Per view: pixels that passed the consistency check and their share of the field of view."""
    if fused.accepted_per_view is None:
        return
    for v, k in zip(per_view, fused.accepted_per_view, strict=True):
        v["accepted"] = int(k)
        if v.get("valid_fov"):
            v["accepted_fraction"] = k / v["valid_fov"]


def acceptance_summary(per_view: list[dict]) -> dict:
    """Median / min over views of the field-of-view share with accepted depth (empty when unknown)."""
    f = [v["accepted_fraction"] for v in per_view if "accepted_fraction" in v]
    if not f:
        return {}
    return {"accepted_fraction_median": float(np.median(f)), "accepted_fraction_min": float(np.min(f)),
            "accepted_fraction_p10": float(np.percentile(f, 10))}


def colmap_depth_and_fuse(cfg: DenseConfig, frames_dir: Path, sfm_dir: Path, out_dir: Path, timings: dict):
    """COLMAP PatchMatch stereo + stereo fusion (needs pycolmap built with CUDA).

    Not exercised in this project's CI (no GPU there); it follows COLMAP's documented workflow
    ``undistort_images`` -> ``patch_match_stereo`` -> ``stereo_fusion``. Masked pixels are
    blacked out for PatchMatch and passed to the fusion as masks. COLMAP's fusion silently
    returns an empty cloud from empty depth maps, so both are counted and an empty result fails.
    """
    import shutil

    import cv2
    import pycolmap

    from pipeline._o3d import o3d
    from pipeline.dense.mvs import FusedPoints
    from pipeline.dense.views import load_model

    if not pycolmap.has_cuda:
        raise ConfigError("dense.backend 'colmap' needs pycolmap built with CUDA; use 'auto' or 'torch'")
    work = out_dir / "colmap_mvs"
    shutil.rmtree(work, ignore_errors=True)
    t0 = time.perf_counter()
    pycolmap.undistort_images(work, sfm_dir / "model", frames_dir / "images")
    fusion_masks = work / "fusion_masks"
    fusion_masks.mkdir(parents=True, exist_ok=True)
    for p in sorted((work / "images").glob("*")):
        m = frames_dir / "masks" / p.name
        mk = cv2.imread(str(m), cv2.IMREAD_GRAYSCALE) if m.is_file() else None
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if mk is not None and img is not None and mk.shape == img.shape[:2]:
            img[mk < 128] = 0
            cv2.imwrite(str(p), img)
            cv2.imwrite(str(fusion_masks / f"{p.name}.png"), mk)
    pm = pycolmap.PatchMatchOptions()
    pm.max_image_size = max(cfg.max_image_size_px, 0) or -1
    pm.geom_consistency = True
    pm.filter = True
    pm.filter_min_ncc = cfg.min_ncc * 0.2  # COLMAP's NCC filter is on its own (bilateral) score
    pm.filter_min_num_consistent = cfg.min_consistent_views
    pycolmap.patch_match_stereo(work, options=pm)
    timings["depth_s"] = time.perf_counter() - t0
    depth_maps = sorted((work / "stereo" / "depth_maps").glob("*.geometric.bin"))
    if not depth_maps:
        raise StageFailed("dense", f"COLMAP PatchMatch wrote no geometric depth maps in {work / 'stereo' / 'depth_maps'}")
    t0 = time.perf_counter()
    fo = pycolmap.StereoFusionOptions()
    fo.min_num_pixels = cfg.min_consistent_views + 1
    fo.max_reproj_error = cfg.max_reproj_error_px * 2
    fo.max_depth_error = cfg.max_rel_depth_diff
    fo.mask_path = str(fusion_masks)
    fused_ply = work / "fused.ply"
    pycolmap.stereo_fusion(fused_ply, work, input_type="geometric", options=fo, output_type="PLY")
    timings["fusion_s"] = time.perf_counter() - t0
    pcd = o3d.io.read_point_cloud(str(fused_ply)) if fused_ply.is_file() else o3d.geometry.PointCloud()
    n = len(pcd.points)
    if n == 0:
        # COLMAP's fusion silently writes an empty cloud when the depth maps are empty
        raise StageFailed(
            "dense",
            f"COLMAP stereo fusion returned 0 points from {len(depth_maps)} depth maps in {work / 'stereo'}; "
            "they are empty (textureless frames, wrong poses or masks); try dense.backend=torch",
        )
    xyz = np.asarray(pcd.points)
    rgb = (np.asarray(pcd.colors) * 255).astype(np.uint8) if pcd.has_colors() else np.full((n, 3), 128, np.uint8)
    nrm = np.asarray(pcd.normals) if pcd.has_normals() else np.zeros((n, 3))
    model = load_model(sfm_dir / "model", frames_dir, cfg.max_image_size_px)
    fused = FusedPoints(xyz, rgb, nrm, np.full(n, cfg.min_consistent_views + 1, np.int32), np.zeros(n))
    from scipy.spatial import cKDTree

    dcam, _ = cKDTree(np.array([v.center for v in model.views])).query(xyz)
    return fused, model, {"num_depth_pixels": n, "median_depth": float(np.median(dcam)), "fx_work": float(model.views[0].K[0, 0])}


def local_outliers_keep(xyz: np.ndarray, k: int, ratio: float, workers: int = 1) -> np.ndarray:
    """Statistical outliers relative to the local density: bool (N,) of the points to keep.

    A point is an outlier when the mean distance to its ``k`` nearest neighbours exceeds
    ``ratio`` x the median of that mean distance over those neighbours. Unlike a global mean +
    std threshold (Open3D's ``remove_statistical_outlier``), this keeps the sparser but valid
    far surface of a tube, whose point spacing grows with depth.
    """
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(xyz).query(xyz, k=k + 1, workers=max(1, workers))
    mean_d = dist[:, 1:].mean(1)
    local = np.median(mean_d[idx[:, 1:]], axis=1)
    return mean_d <= ratio * local


def cloud_voxel(cfg: DenseConfig, stats: dict) -> float:
    """Voxel of the fused cloud, SfM units: ``dense.voxel_size`` or one working pixel at the median depth."""
    voxel = cfg.voxel_size if cfg.voxel_size > 0 else stats["median_depth"] / stats["fx_work"]
    stats["voxel_size"] = float(voxel)
    return float(voxel)


def clean_cloud(fused, centers: np.ndarray, cfg: DenseConfig, stats: dict):
    """(Open3D cloud, per-point scalars): voxel grid (SfM units), statistical outliers removed,
    normals to cameras. Scalars: ``num_views`` (most depth maps agreeing on a point of the voxel,
    own view included) and ``tri_angle_deg`` (widest angle between agreeing rays; NaN where the
    input did not say)."""
    from pipeline._o3d import o3d
    from pipeline.dense.stream import VoxelAccumulator

    acc = VoxelAccumulator(cloud_voxel(cfg, stats))
    acc.add(fused.xyz, fused.rgb, fused.normals, fused.num_views, fused.max_angle_deg)
    xyz, rgb, normals, num_views, angle = acc.result()  # idempotent on a cloud streamed into the same grid
    has_normals = np.abs(normals).sum() > 0
    idx = np.arange(len(xyz))
    if cfg.outlier_neighbors > 0 and len(xyz) > cfg.outlier_neighbors * 2:
        keep = local_outliers_keep(xyz, cfg.outlier_neighbors, cfg.outlier_std_ratio, cfg.num_threads)
        idx = idx[keep]
        stats["outliers_removed"] = int(len(xyz) - len(idx))
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz[idx])
    pcd.colors = o3d.utility.Vector3dVector(rgb[idx].astype(np.float64) / 255.0)
    if has_normals:
        pcd.normals = o3d.utility.Vector3dVector(normals[idx])
    else:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    nrm = np.asarray(pcd.normals)
    good = np.linalg.norm(nrm, axis=1) > 0.5
    if not good.all():
        # points whose every depth-map normal was undefined (depth edges): drop them
        stats["dropped_without_normal"] = int((~good).sum())
        pcd = pcd.select_by_index(np.nonzero(good)[0])
        idx = idx[good]
        nrm = np.asarray(pcd.normals)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True).clip(1e-12)
    # orient towards the nearest camera centre
    pts = np.asarray(pcd.points)
    from scipy.spatial import cKDTree

    _, ci = cKDTree(centers).query(pts)
    flip = np.sum(nrm * (centers[ci] - pts), 1) < 0
    nrm[flip] *= -1
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    return pcd, {"num_views": num_views[idx].astype(np.float64), "tri_angle_deg": angle[idx]}


def poisson_surface(pcd, depth: int, trim_quantile: float):
    """Screened Poisson mesh trimmed by density and to the cloud's bounding box."""
    from pipeline._o3d import o3d

    # the octree cell is far coarser than the cloud's voxel: thin the input to a few points per
    # cell first (Poisson time grows with the point count, not with the depth alone)
    extent = float(np.max(pcd.get_axis_aligned_bounding_box().get_extent()))
    cell = extent / (2**depth)
    thin = pcd.voxel_down_sample(cell / 3) if cell > 0 else pcd
    # one thread: the threaded PoissonRecon in Open3D 0.20 segfaults now and then on a busy
    # machine (isl-org/Open3D#6828, #7229; seen here in CI) and is not deterministic; it is
    # also faster on these clouds (1.1 s vs 1.6 s for 160k points at depth 8)
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        thin, depth=depth, scale=1.1, linear_fit=False, n_threads=1)
    dens = np.asarray(dens)
    if trim_quantile > 0 and len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, trim_quantile))
    bbox = pcd.get_axis_aligned_bounding_box()
    mesh = mesh.crop(bbox)
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def run(cfg: DenseConfig, *, frames_dir: Path | None, sfm_dir: Path, out_dir: Path,
        colmap: Path | None = None) -> DenseResult:
    """Dense cloud and surface of the SfM model in ``sfm_dir``, and of each further SfM fragment.

    Args:
        cfg: stage configuration (``preset`` applied first).
        frames_dir: frames stage folder (``images/``, ``masks/``); unused with ``colmap``.
        sfm_dir: sfm stage folder (``model/``; ``fragments/<k>/model`` listed in ``sfm.json``).
        out_dir: receives ``cloud.ply`` (SfM units, colours, normals), ``surface.ply``, ``dense.json``
            of the largest model, and ``fragments/<k>/`` (the same files) of each further fragment
            when ``cfg.fragments``; ``dense.json["fragments"]`` lists them all, fragment 0 first.
        colmap: an existing COLMAP workspace (see :mod:`pipeline.dense.workspace`): its
            ``fused.ply``, else its depth maps, else its images are used (one model, no fragments).

    Raises:
        StageFailed: empty depth maps or an empty fused cloud of the largest model (a further
            fragment that fails is listed with its reason in ``dense.json``, the stage goes on).
        InputError: a missing model, or a COLMAP workspace the stage cannot use (named).
    """
    import pycolmap

    cfg = resolve(cfg)
    sfm_dir, out_dir = Path(sfm_dir), Path(out_dir)
    if not (sfm_dir / "model").is_dir():
        raise InputError(f"{sfm_dir / 'model'} not found; run the sfm stage first")
    backend = cfg.backend
    if backend == "auto":
        backend = "colmap" if pycolmap.has_cuda else "torch"
    t_all = time.perf_counter()
    listed = sfm_fragments(sfm_dir) if colmap is None else []
    summary, result = _reconstruct(cfg, backend, frames_dir, sfm_dir, out_dir, colmap)
    frags = [_fragment_entry(listed[0] if listed else {"id": 0}, ".", summary)]
    if cfg.fragments:
        for f in listed[1:]:
            fid = int(f["id"])
            fdir = out_dir / "fragments" / str(fid)
            log.info("dense: fragment %d (%d frames)", fid, len(f.get("frames", [])))
            try:
                fsum, _ = _reconstruct(cfg, backend, frames_dir, sfm_dir / f["path"], fdir, None)
                frags.append(_fragment_entry(f, f"fragments/{fid}", fsum))
            except StageFailed as exc:
                # a fragment that yields no dense cloud is a result to report, not the stage's failure
                log.warning("dense: fragment %d failed: %s", fid, exc)
                frags.append({"id": fid, "path": f"fragments/{fid}", "frames": len(f.get("frames", [])),
                              "status": "failed", "reason": str(exc)})
    summary["fragments"] = frags
    summary["timings_s"]["all_fragments_s"] = time.perf_counter() - t_all
    write_json(out_dir / "dense.json", summary)
    if len(frags) > 1:
        log.info("dense: %d fragments: %s", len(frags), ", ".join(
            f"{f['id']}: {f['num_points']} points" if f["status"] == "ok" else f"{f['id']}: failed" for f in frags))
    return result


def sfm_fragments(sfm_dir: Path) -> list[dict]:
    """The fragments ``sfm.json`` lists whose ``model/`` exists (fragment 0 = the top-level model)."""
    from pipeline.io_utils import read_json

    path = Path(sfm_dir) / "sfm.json"
    info = read_json(path) if path.is_file() else {}
    out = []
    for k, f in enumerate(info.get("fragments") or []):
        f = {"id": k, **f}
        if (Path(sfm_dir) / f.get("path", f"fragments/{f['id']}") / "model").is_dir():
            out.append({"path": f"fragments/{f['id']}", **f})
    return out


def _fragment_entry(frag: dict, path: str, summary: dict) -> dict:
    return {
        "id": int(frag.get("id", 0)),
        "path": path,
        "frames": len(frag["frames"]) if "frames" in frag else summary["num_views"],
        "status": "ok",
        "num_views": summary["num_views"],
        "num_points": summary["num_points"],
        "num_surface_vertices": summary["num_surface_vertices"],
        **{k: summary[k] for k in ("accepted_fraction_median", "accepted_fraction_min") if k in summary},
        "voxel_size": summary.get("voxel_size"),
        "seconds": summary["timings_s"].get("total_s"),
    }


def _depth_and_fuse(cfg: DenseConfig, backend: str, frames_dir: Path | None, sfm_dir: Path, out_dir: Path,
                    colmap: Path | None, timings: dict) -> tuple[FusedPoints, SparseModel, dict, str]:
    """(fused points, model, stats, what made them) of the COLMAP workspace ``colmap`` when given,
    else of ``sfm_dir/model`` by ``backend``."""
    if colmap is not None:
        import torch

        from pipeline.dense.ingest import workspace_depth_and_fuse
        from pipeline.dense.workspace import find_workspace

        torch.set_num_threads(max(1, cfg.num_threads))
        return workspace_depth_and_fuse(cfg, find_workspace(colmap), out_dir, timings, _torch_device(cfg.device))
    log.info("dense: %s backend", backend)
    if backend == "colmap":
        return (*colmap_depth_and_fuse(cfg, Path(frames_dir), sfm_dir, out_dir, timings), backend)
    return (*torch_depth_and_fuse(cfg, sfm_dir / "model", timings, out_dir=out_dir, frames_dir=Path(frames_dir)), backend)


def _write_cloud(path: Path, pcd, scalars: dict[str, np.ndarray]) -> None:
    """The cleaned cloud as PLY: points (SfM units), normals, 8-bit colours and the per-point ``scalars``."""
    from pipeline.report.ply import write_ply

    write_ply(path, np.asarray(pcd.points), normals=np.asarray(pcd.normals),
              colors=np.clip(np.round(np.asarray(pcd.colors) * 255), 0, 255).astype(np.uint8), scalars=scalars,
              comments=["units sfm (arbitrary scale)", "num_views depth maps agreeing on the point (own included)",
                        "tri_angle_deg widest angle between agreeing rays (deg)"])


def _write_surface(cfg: DenseConfig, pcd, out_dir: Path, timings: dict) -> tuple[Path | None, int]:
    """Poisson ``surface.ply`` of the cleaned cloud, unless turned off or under 100 points: (path or None, vertices)."""
    from pipeline._o3d import o3d

    if not (cfg.poisson_depth > 0 and len(pcd.points) >= 100):
        return None, 0
    t0 = time.perf_counter()
    mesh = poisson_surface(pcd, cfg.poisson_depth, cfg.poisson_trim_quantile)
    timings["surface_s"] = time.perf_counter() - t0
    surface_path = out_dir / "surface.ply"
    with atomic_path(surface_path) as tmp:
        o3d.io.write_triangle_mesh(str(tmp), mesh)
    return surface_path, len(mesh.vertices)


def _summary(cfg: DenseConfig, backend: str, model: SparseModel, stats: dict, n_raw: int, n: int, n_vert: int,
             timings: dict) -> dict:
    """The content of ``dense.json`` for one model (``fragments`` added by :func:`run`)."""
    return {
        "backend": backend,
        "num_views": len(model.views),
        "width": int(model.views[0].shape[1]),
        "height": int(model.views[0].shape[0]),
        "num_depth_pixels": stats["num_depth_pixels"],
        "num_fused_points": n_raw,
        "num_points": n,
        "num_surface_vertices": n_vert,
        **acceptance_summary(stats.get("views", [])),
        "voxel_size": stats.get("voxel_size"),
        "units": "sfm (arbitrary scale)",
        "timings_s": timings,
        **({"input": stats["input"]} if "input" in stats else {}),
        "config": dataclasses.asdict(cfg),
        "views": stats.get("views", []),
    }


def _reconstruct(cfg: DenseConfig, backend: str, frames_dir: Path | None, sfm_dir: Path, out_dir: Path,
                 colmap: Path | None) -> tuple[dict, DenseResult]:
    """Depth maps, fusion, clean-up and surface of the model ``sfm_dir/model`` into ``out_dir``."""
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    fused, model, stats, backend = _depth_and_fuse(cfg, backend, frames_dir, sfm_dir, out_dir, colmap, timings)
    n_raw = int(stats.get("num_fused_raw", len(fused.xyz)))  # consistent pixels, before the voxel grid
    if len(fused.xyz) == 0:
        raise StageFailed(
            "dense",
            f"no depth survived the consistency check ({stats['num_depth_pixels']} depth pixels, "
            f"{cfg.min_consistent_views} agreeing views required); lower dense.min_consistent_views or "
            "dense.min_ncc, or check the SfM poses",
        )
    t0 = time.perf_counter()
    pcd, scalars = clean_cloud(fused, np.array([v.center for v in model.views]), cfg, stats)
    timings["cleanup_s"] = time.perf_counter() - t0
    n = len(pcd.points)
    if n == 0:
        raise StageFailed("dense", f"clean-up removed all {n_raw} fused points; raise dense.outlier_std_ratio")
    _write_cloud(out_dir / "cloud.ply", pcd, scalars)
    surface_path, n_vert = _write_surface(cfg, pcd, out_dir, timings)
    timings["total_s"] = time.perf_counter() - t_all
    summary = _summary(cfg, backend, model, stats, n_raw, n, n_vert, timings)
    summary_path = write_json(out_dir / "dense.json", summary)
    log.info("dense: %d points (%d fused), %.1f s", n, n_raw, timings["total_s"])
    return summary, DenseResult(
        cloud_path=out_dir / "cloud.ply",
        surface_path=surface_path,
        summary_path=summary_path,
        backend=backend,
        num_points=n,
        num_raw_points=n_raw,
        num_surface_vertices=n_vert,
        timings_s=timings,
    )
