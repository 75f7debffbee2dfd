"""The ``report`` stage: error maps, statistics, plots and ``report.html``.

With a CT mesh, everything is measured in the CT frame in millimetres: the cloud (and surface,
camera centres) are mapped by ``T_ct_from_cloud`` from ``registration.json`` (a similarity, scale
included), or taken as already in CT mm when no registration is given. Without a CT mesh the
report shows the reconstruction alone, in SfM units.
"""

from __future__ import annotations

import html
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import apply
from pipeline.io.mesh import check_units, mesh_suffix, read_surface
from pipeline.io_utils import atomic_path, read_json, require_file, write_json, write_text
from pipeline.log import get_logger
from pipeline.mesh_utils import decimate, merge_coincident_vertices
from pipeline.report.config import ReportConfig
from pipeline.report.errormap import (
    SIGN_CONVENTION,
    coverage_distances,
    signed_distances,
    vertex_areas,
    vertex_normals,
)
from pipeline.report.ply import PlyData, read_ply, write_ply
from pipeline.report.stats import (
    cloud_statistics,
    coverage_metrics,
    distance_metrics,
    histogram,
    path_length,
    robust_frame,
)
from pipeline.sampling import subsample_indices

log = get_logger(__name__)

SIGNED_CMAP = ("turbo", "Turbo")
"""(matplotlib, plotly) colour maps of signed distances: red = lumen side, green = on the wall, blue = behind it."""
COVERAGE_CMAP = ("viridis", "Viridis")
"""(matplotlib, plotly) colour maps of coverage distances: dark = covered, yellow = far."""


@dataclass
class ReportResult:
    """Paths written by :func:`run` (None where not produced) and headline numbers."""

    out_dir: Path
    report_html: Path
    metrics_json: Path
    histogram_csv: Path
    mode: str
    """'ct' (error maps against a CT mesh) or 'reconstruction_only'."""
    aligned_cloud_ply: Path | None = None
    aligned_surface_ply: Path | None = None
    ct_vtk: Path | None = None
    """CT mesh with coverage and signed-error scalars, legacy VTK (3D Slicer, ParaView)."""
    ct_vtp: Path | None = None
    """The same as VTK XML PolyData."""
    cloud_vtp: Path | None = None
    """Aligned cloud (CT mm) with its signed distance ``distance_mm`` (and the cloud's own
    scalars) as VTK XML PolyData."""
    errors_csv: Path | None = None
    colored_plys: list[Path] = field(default_factory=list)
    pngs: list[Path] = field(default_factory=list)
    rms_mm: float | None = None
    median_mm: float | None = None
    p95_mm: float | None = None
    inlier_fraction: float | None = None
    coverage_percent: float | None = None
    seconds: float = 0.0


# ---------------------------------------------------------------------------------------------- inputs


def load_registration(path: Path) -> dict:
    """Read ``registration.json``; validate ``T_ct_from_cloud`` (4x4 similarity)."""
    reg = read_json(path)
    T = np.asarray(reg.get("T_ct_from_cloud"), dtype=np.float64) if "T_ct_from_cloud" in reg else None
    if T is None or T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{path}: 'T_ct_from_cloud' must be a finite 4x4 matrix; rerun the register stage")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(f"{path}: last row of T_ct_from_cloud must be [0, 0, 0, 1]")
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    if not s > 0:
        raise InputError(f"{path}: T_ct_from_cloud has a non-positive determinant (a reflection or collapse)")
    reg["T_ct_from_cloud"] = T
    reg.setdefault("scale", s)
    return reg


def load_cameras(path: Path) -> tuple[np.ndarray, list[str]]:
    """Camera centres (K, 3) and image names from ``cameras.json``, in the file's order."""
    data = read_json(path)
    images = data.get("images") if isinstance(data, dict) else None
    if not isinstance(images, list):
        raise InputError(f"{path}: expected {{'images': [...]}}; rerun the sfm stage")
    centres, names = [], []
    for i, im in enumerate(images):
        if "center" in im:
            c = np.asarray(im["center"], np.float64)
        elif "cam_from_world" in im:
            M = np.asarray(im["cam_from_world"], np.float64).reshape(4, 4)
            c = -M[:3, :3].T @ M[:3, 3]
        else:
            raise InputError(f"{path}: image {i} has neither 'center' nor 'cam_from_world'")
        centres.append(c)
        names.append(str(im.get("name", i)))
    return np.asarray(centres, np.float64).reshape(-1, 3), names


def _rotate_normals(T: np.ndarray, normals: np.ndarray | None) -> np.ndarray | None:
    if normals is None:
        return None
    n = normals @ T[:3, :3].T
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


# ---------------------------------------------------------------------------------------------- writers


def _write_csv(path: Path, header: list[str], columns: list[np.ndarray], fmts: list[str]) -> Path:
    data = np.column_stack([np.asarray(c, np.float64) for c in columns]) if columns and len(columns[0]) else None
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(",".join(header) + "\n")
            if data is not None:
                np.savetxt(fh, data, fmt=fmts, delimiter=",")
    return path


def _write_histogram_csv(path: Path, quantity: str, hist) -> Path:
    lines = ["quantity,bin_lo,bin_hi,count,fraction"]
    for lo, hi, c, f in zip(hist.lo, hist.hi, hist.counts, hist.fractions, strict=True):
        lines.append(f"{quantity},{lo:.6g},{hi:.6g},{int(c)},{f:.6g}")
    return write_text(path, "\n".join(lines) + "\n")


def _rgb8(rgb01: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(rgb01) * 255), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------- run


def run(
    cfg: ReportConfig,
    *,
    out_dir: Path,
    cloud: Path,
    ct_mesh: Path | None = None,
    registration: Path | None = None,
    surface: Path | None = None,
    cameras: Path | None = None,
    extra_metrics: dict | None = None,
    run_dirs=None,
    units: str = "mm",
) -> ReportResult:
    """Write error maps, statistics, plots and ``report.html`` into ``out_dir``.

    Args:
        cfg: report configuration.
        out_dir: output folder (created).
        cloud: dense cloud PLY in SfM units (colours/normals/scalars kept).
        ct_mesh: CT mesh (``ct_mesh.ply`` of the ct stage, or any mesh file the ct stage reads: STL,
            PLY, OBJ, OFF, VTK, VTP, optionally .gz), in ``units``; its vertex normals (else its
            winding) point into the lumen. None: reconstruction-only report.
        registration: ``registration.json`` with ``T_ct_from_cloud``; None with a CT mesh: the cloud
            is already in CT mm.
        surface: Poisson mesh PLY (SfM units), optional.
        cameras: ``cameras.json`` (SfM units), optional.
        extra_metrics: shown in the report and merged into ``metrics.json`` (top level; a key that
            clashes with a report key is stored as ``extra_<key>``).
        run_dirs: :class:`pipeline.report.reconstruction.RunDirs` (frames, sfm, dense folders):
            without a CT mesh the report then shows each SfM fragment (camera path, reprojection
            error, track lengths, frames beside their depth maps, accepted depth per frame).
        units: units of ``ct_mesh`` ('mm', 'cm', 'm'), checked as the ct stage checks them.

    Returns:
        :class:`ReportResult`.

    Raises:
        InputError: a missing or unreadable input (the message names it).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cloud_data = read_ply(require_file(cloud, "cloud"))
    if len(cloud_data.vertices) == 0:
        raise InputError(f"{cloud} has no points; the dense stage produced an empty cloud")
    surf_data = read_ply(require_file(surface, "surface")) if surface is not None else None
    if surf_data is not None and (surf_data.faces is None or len(surf_data.faces) == 0):
        log.warning("surface %s has no triangles; ignored", surface)
        surf_data = None
    centres, names = load_cameras(require_file(cameras, "cameras")) if cameras is not None else (np.zeros((0, 3)), [])
    reg = load_registration(require_file(registration, "registration")) if registration is not None else None
    if ct_mesh is None:
        res = _run_reconstruction_only(cfg, out_dir, cloud_data, surf_data, centres, names, reg, extra_metrics,
                                       run_dirs)
    else:
        ct = load_ct_target(require_file(ct_mesh, "CT mesh"), units)
        res = _run_ct(cfg, out_dir, cloud_data, surf_data, centres, names, reg, ct, Path(ct_mesh), extra_metrics,
                      reg_dir=Path(registration).parent if registration is not None else None, run_dirs=run_dirs)
    res.seconds = time.perf_counter() - t0
    summary = {k: (str(v) if isinstance(v, Path) else [str(x) for x in v] if isinstance(v, list) else v)
               for k, v in asdict(res).items()}
    write_json(out_dir / "report.json", summary)
    log.info("report written: %s (%.1f s)", Path(res.report_html).name, res.seconds)
    return res


def load_ct_target(path: Path, units: str = "mm") -> PlyData:
    """The CT mesh of the error map, in mm, through the one mesh reader and the ct stage's unit checks.

    A PLY keeps its vertex normals (``ct_mesh.ply``'s point into the lumen). Other formats have
    none and their coinciding vertices are merged, as the ct stage merges them: an STL stores each
    triangle's corners apart, and the CT error map is painted per vertex.

    Raises:
        InputError: a missing, unknown, corrupt or empty mesh, or a size impossible in ``units``.
    """
    mesh = read_surface(path, units)
    V, F = mesh.vertices_mm, mesh.faces
    extent = V.max(axis=0) - V.min(axis=0)
    for w in check_units(extent, units, str(path)):
        log.warning("%s", w)
    if mesh_suffix(Path(path)) != ".ply":
        V, F = merge_coincident_vertices(V, F, float(np.max(extent)) * 1e-9)
    return PlyData(vertices=V, faces=F, normals=mesh.normals)


def signed_color_range(cfg: ReportConfig, signed_mm: np.ndarray) -> float:
    """Half-range (mm) of the signed-distance colour scale (see ``ReportConfig.signed_color_range_mm``)."""
    if cfg.signed_color_range_mm > 0:
        return float(cfg.signed_color_range_mm)
    if len(signed_mm) == 0:
        return float(cfg.max_distance_mm)
    r = np.ceil(np.percentile(np.abs(signed_mm), 95) / 0.5) * 0.5
    return float(min(max(r, 0.5), cfg.max_distance_mm))


def _merge_extra(metrics: dict, extra: dict | None) -> None:
    for k, v in (extra or {}).items():
        metrics[f"extra_{k}" if k in metrics else k] = v


FRAGMENT_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22",
                    "#7f7f7f", "#ff7f0e")
"""One colour per SfM fragment (by id) in the 3-D view and the fragment table."""


def fragment_colour(fid: int) -> str:
    return FRAGMENT_COLOURS[int(fid) % len(FRAGMENT_COLOURS)]


def _ct_fragments(cfg, reg: dict, reg_dir: Path | None, run_dirs, V, F, N, tree, areas, main_pts, main_signed,
                  main_path) -> dict | None:
    """The fragments of a CT run (``registration.json["fragments"]``, more than one): per fragment
    its registration verdict and, for those that registered, its cloud's distances to the CT; the
    registered fragments together (``merged``: coverage and distances). None with one model.

    Fragment 0 is the main cloud (already mapped); fragment k's points are the register stage's
    ``fragments/<k>/aligned_cloud.ply`` (CT mm), its camera path the sfm stage's
    ``fragments/<k>/cameras.json`` mapped by its own ``T_ct_from_cloud``.
    """
    listed = reg.get("fragments") or []
    if len(listed) < 2:
        return None
    rows, figs, all_pts, all_signed = [], [], [], []
    per = max(1000, cfg.html_max_points // max(1, sum(bool(e.get("success")) for e in listed)))
    for e in listed:
        fid = int(e["id"])
        row = {k: e.get(k) for k in ("id", "frames", "points", "cameras", "status", "success", "scale", "rms_mm",
                                     "inlier_fraction", "confidence", "failure_reason")}
        rows.append(row)
        if not e.get("success"):
            continue
        T = np.asarray(e["T_ct_from_cloud"], np.float64)
        if e.get("path") == ".":
            pts, signed, cams = main_pts, main_signed, main_path
        else:
            aligned = (reg_dir / e["path"] / "aligned_cloud.ply") if reg_dir is not None else None
            if aligned is None or not aligned.is_file():
                row["status"] = "registered, aligned cloud missing"
                log.warning("fragment %d: %s not found; not shown", fid, aligned)
                continue
            pts = read_ply(aligned).vertices
            signed, _, _ = signed_distances(pts, V, F, N, tree=tree)
            cams = None
            sfm = getattr(run_dirs, "sfm", None)
            if sfm is not None and (Path(sfm) / e["path"] / "cameras.json").is_file():
                cams = apply(T, load_cameras(Path(sfm) / e["path"] / "cameras.json")[0])
        dm = distance_metrics(signed, cfg.inlier_threshold_mm)
        row["cloud_to_ct"] = {k: dm[k] for k in ("median_mm", "rms_mm", "p95_mm", "inlier_fraction")}
        all_pts.append(pts)
        all_signed.append(signed)
        sub = subsample_indices(len(pts), per, fid)
        figs.append(dict(points=pts[sub], color=fragment_colour(fid), centres=cams,
                         name=f"fragment {fid}: {e.get('frames')} frames, scale {e['scale']:.3g}"))
    merged = None
    if all_pts:
        P = np.concatenate(all_pts)
        d = np.concatenate(all_signed)
        cov = coverage_distances(P, V, float(cfg.max_distance_mm))
        dm = distance_metrics(d, cfg.inlier_threshold_mm)
        merged = {"fragments": [r["id"] for r in rows if r.get("cloud_to_ct")], "points": int(len(P)),
                  **{k: dm[k] for k in ("median_mm", "rms_mm", "p95_mm", "inlier_fraction")},
                  "coverage_percent": coverage_metrics(cov, areas, cfg.coverage_threshold_mm)["coverage_percent"]}
    return {"rows": rows, "figs": figs, "merged": merged, "placement": reg.get("placement") or []}


def _fragment_section(frag: dict) -> tuple[str, str]:
    from pipeline.report import html as H

    rows = []
    for r in frag["rows"]:
        c = r.get("cloud_to_ct") or {}
        rows.append([r["id"], r.get("frames"), r.get("points"), r.get("scale"), r.get("status"),
                     r.get("rms_mm") if r.get("success") else None, c.get("median_mm"), c.get("p95_mm"),
                     r.get("failure_reason") or ""])
    m = frag["merged"]
    note = ("Each SfM fragment has its own frame and scale and is registered to the CT on its own; "
            "only those that registered are drawn in the 3-D view and merged. ")
    note += (f"Merged ({', '.join(map(str, m['fragments']))}): {m['points']} points, median {m['median_mm']:.3g} mm, "
             f"coverage {m['coverage_percent']:.1f} % of the CT." if m else "No fragment registered.")
    for c in frag["placement"]:  # see pipeline.register.stage.placement_checks
        a, b = c["fragments"]
        note += (f" Fragments {a} and {b}: {c['gap_mm']:.1f} mm apart across {c['keyframes_between']} unregistered "
                 f"keyframes, {c['expected_gap_mm']:.1f} mm expected at their camera speed: "
                 + ("consistent." if c["consistent"] else "INCONSISTENT, one of the two is placed wrongly."))
    body = H.table(["fragment", "frames", "points", "scale (mm per SfM unit)", "registration", "registration RMS (mm)",
                    "median |d| to CT (mm)", "p95 |d| (mm)", "why it failed"], rows,
                   colors=[fragment_colour(r["id"]) if r.get("cloud_to_ct") else None for r in frag["rows"]])
    return "SfM fragments", body + f"<p class='note'>{html.escape(note)}</p>"


# ---------------------------------------------------------------------------------------------- shared parts


@dataclass
class _Aligned:
    """The cloud, camera path and surface mapped by ``T_ct_from_cloud`` (identity without a registration)."""

    T: np.ndarray
    pts: np.ndarray
    path: np.ndarray
    surf_pts: np.ndarray | None


def _align(reg: dict | None, cloud_data: PlyData, surf_data: PlyData | None, centres: np.ndarray) -> _Aligned:
    """Map the cloud, the camera centres and the surface into the report's frame."""
    T = reg["T_ct_from_cloud"] if reg is not None else np.eye(4)
    return _Aligned(T=T, pts=apply(T, cloud_data.vertices), path=apply(T, centres) if len(centres) else centres,
                    surf_pts=apply(T, surf_data.vertices) if surf_data is not None else None)


def _write_page(out_dir: Path, page: str, metrics: dict) -> tuple[Path, Path]:
    """Write ``report.html`` and ``metrics.json``; return their paths."""
    return write_text(out_dir / "report.html", page), write_json(out_dir / "metrics.json", metrics)


# ---------------------------------------------------------------------------------------------- CT report


@dataclass
class _ErrorMaps:
    """The cloud (and surface) against the CT mesh, CT frame, mm: per point, per CT vertex, statistics, colours."""

    tree: object
    areas: np.ndarray
    signed: np.ndarray
    closest: np.ndarray
    cface: np.ndarray
    coverage: np.ndarray
    ct_signed: np.ndarray
    dm: dict
    crange: float
    cm: dict
    hist: object
    cloud_rgb: np.ndarray
    err_rgb: np.ndarray
    surf_signed: np.ndarray | None = None
    sm: dict | None = None


@dataclass
class _CtFiles:
    """Paths of the PLY, VTK/VTP and CSV files of the CT report."""

    aligned_cloud: Path
    aligned_surface: Path | None
    ct_vtk: Path
    ct_vtp: Path
    cloud_vtp: Path
    errors_csv: Path
    hist_csv: Path
    colored: list[Path]


def _ct_normals(ct: PlyData, ct_path) -> np.ndarray:
    """The CT mesh's vertex normals, else (with a warning) those of its winding."""
    if ct.normals is None or not np.all(np.isfinite(ct.normals)):
        log.warning("%s has no vertex normals; using the winding (sign is right only if it faces the lumen)", ct_path)
        return vertex_normals(ct.vertices, ct.faces)
    return ct.normals


def _paint_onto_ct(n_vertices: int, F: np.ndarray, cface: np.ndarray, signed: np.ndarray) -> np.ndarray:
    """Per CT vertex, the mean signed distance of the points whose closest triangle touches it (NaN: none)."""
    # the cloud's error painted onto the CT
    acc = np.zeros(n_vertices)
    cnt = np.zeros(n_vertices)
    for k in range(3):
        np.add.at(acc, F[cface, k], signed)
        np.add.at(cnt, F[cface, k], 1.0)
    return np.divide(acc, cnt, out=np.full(n_vertices, np.nan), where=cnt > 0)


def _ct_error_maps(cfg, V: np.ndarray, F: np.ndarray, N: np.ndarray, al: _Aligned) -> _ErrorMaps:
    """Signed distances, coverage, the error painted onto the CT, their statistics and colours."""
    from pipeline.report import render as R
    from pipeline.spatial import CovarianceTree

    maxd = float(cfg.max_distance_mm)
    tree = CovarianceTree(V, F)
    signed, closest, cface = signed_distances(al.pts, V, F, N, tree=tree)
    coverage = coverage_distances(al.pts, V, maxd)
    areas = vertex_areas(V, F)
    ct_signed = _paint_onto_ct(len(V), F, cface, signed)
    crange = signed_color_range(cfg, signed)
    maps = _ErrorMaps(
        tree=tree, areas=areas, signed=signed, closest=closest, cface=cface, coverage=coverage, ct_signed=ct_signed,
        dm=distance_metrics(signed, cfg.inlier_threshold_mm), crange=crange,
        cm=coverage_metrics(coverage, areas, cfg.coverage_threshold_mm),
        hist=histogram(signed, -maxd, maxd, cfg.histogram_bin_mm),
        cloud_rgb=R.colormap_rgb(signed, SIGNED_CMAP[0], -crange, crange),
        err_rgb=np.where(np.isfinite(ct_signed)[:, None],
                         R.colormap_rgb(np.nan_to_num(ct_signed), SIGNED_CMAP[0], -crange, crange), 0.75),
    )
    if al.surf_pts is not None:
        maps.surf_signed, _, _ = signed_distances(al.surf_pts, V, F, N, tree=tree)
        maps.sm = distance_metrics(maps.surf_signed, cfg.inlier_threshold_mm)
    return maps


def _write_aligned_plys(out_dir: Path, cloud_data: PlyData, surf_data: PlyData | None, al: _Aligned,
                        maps: _ErrorMaps, cloud_normals, scalars: dict) -> tuple[Path, Path | None, list[Path]]:
    """Write the cloud and surface in CT mm with their distances, plain and coloured by them."""
    from pipeline.report import render as R

    crange = maps.crange
    colored = []
    comments = ["units mm", "frame CT", "distance_mm signed distance to the CT mesh (>0 lumen side)"]
    aligned_cloud = write_ply(out_dir / "aligned_cloud.ply", al.pts, normals=cloud_normals, colors=cloud_data.colors,
                              scalars=scalars, comments=comments)
    colored.append(write_ply(out_dir / "aligned_cloud_distance_colored.ply", al.pts, normals=cloud_normals,
                             colors=_rgb8(maps.cloud_rgb),
                             comments=comments + [f"colour {SIGNED_CMAP[0]} over +-{crange} mm"]))
    aligned_surface = None
    if surf_data is not None:
        sscalars = dict(surf_data.scalars)
        sscalars["distance_mm"] = maps.surf_signed
        aligned_surface = write_ply(out_dir / "aligned_surface.ply", al.surf_pts, faces=surf_data.faces,
                                    normals=_rotate_normals(al.T, surf_data.normals), colors=surf_data.colors,
                                    scalars=sscalars, comments=comments)
        colored.append(write_ply(out_dir / "aligned_surface_distance_colored.ply", al.surf_pts, faces=surf_data.faces,
                                 colors=_rgb8(R.colormap_rgb(maps.surf_signed, SIGNED_CMAP[0], -crange, crange)),
                                 comments=comments))
    return aligned_cloud, aligned_surface, colored


def _write_ct_meshes(cfg, out_dir: Path, V, F, N, al: _Aligned, maps: _ErrorMaps, cloud_normals,
                     scalars: dict) -> tuple[Path, Path, Path, list[Path]]:
    """Write the CT error map (VTP, legacy VTK, two coloured PLYs) and the aligned cloud as VTP."""
    from pipeline.report import render as R
    from pipeline.report.vtk import write_vtk_polydata, write_vtp_polydata

    maxd = float(cfg.max_distance_mm)
    coverage = maps.coverage
    ct_scalars = {"coverage_distance_mm": coverage,
                  "covered": (coverage <= cfg.coverage_threshold_mm).astype(np.float64),
                  "signed_error_mm": maps.ct_signed}
    ct_vtp = write_vtp_polydata(out_dir / "ct_errormap.vtp", V, F, normals=N, point_scalars=ct_scalars)
    cloud_vtp = write_vtp_polydata(out_dir / "aligned_cloud.vtp", al.pts, normals=cloud_normals,
                                   point_scalars={"distance_mm": maps.signed, **scalars})  # distance_mm first: active
    ct_vtk = write_vtk_polydata(
        out_dir / "ct_errormap.vtk", V, F, normals=N, point_scalars=ct_scalars,
        title=f"endorecon CT error map, mm; coverage capped at {maxd} mm; signed_error_mm NaN where no point",
    )
    cov_rgb = R.colormap_rgb(coverage, COVERAGE_CMAP[0], 0.0, maxd)
    colored = [
        write_ply(out_dir / "ct_coverage_colored.ply", V, faces=F, normals=N, colors=_rgb8(cov_rgb),
                  scalars={"coverage_distance_mm": coverage},
                  comments=["units mm", "frame CT", f"colour {COVERAGE_CMAP[0]} over 0..{maxd} mm"]),
        write_ply(out_dir / "ct_error_colored.ply", V, faces=F, normals=N, colors=_rgb8(maps.err_rgb),
                  comments=["units mm", "frame CT", "grey: no reconstruction point projects here"]),
    ]
    return ct_vtp, cloud_vtp, ct_vtk, colored


def _write_ct_csvs(cfg, out_dir: Path, al: _Aligned, maps: _ErrorMaps) -> tuple[Path, Path]:
    """Write ``errors.csv`` (per point: position, signed distance, closest CT point) and ``histogram.csv``."""
    pts, signed, closest = al.pts, maps.signed, maps.closest
    inlier = np.abs(signed) <= cfg.inlier_threshold_mm
    errors_csv = _write_csv(
        out_dir / "errors.csv",
        ["point_index", "x_mm", "y_mm", "z_mm", "signed_distance_mm", "closest_x_mm", "closest_y_mm",
         "closest_z_mm", "closest_face", "inlier"],
        [np.arange(len(pts)), pts[:, 0], pts[:, 1], pts[:, 2], signed, closest[:, 0], closest[:, 1],
         closest[:, 2], maps.cface, inlier],
        ["%d", "%.5f", "%.5f", "%.5f", "%.5f", "%.5f", "%.5f", "%.5f", "%d", "%d"],
    )
    return errors_csv, _write_histogram_csv(out_dir / "histogram.csv", "signed_distance_mm", maps.hist)


def _write_ct_files(cfg, out_dir: Path, cloud_data: PlyData, surf_data: PlyData | None, V, F, N, al: _Aligned,
                    maps: _ErrorMaps) -> _CtFiles:
    """Write every data file of the CT report: PLYs, VTP/VTK and CSVs."""
    cloud_normals = _rotate_normals(al.T, cloud_data.normals)
    scalars = dict(cloud_data.scalars)
    scalars["distance_mm"] = maps.signed
    aligned_cloud, aligned_surface, colored = _write_aligned_plys(out_dir, cloud_data, surf_data, al, maps,
                                                                  cloud_normals, scalars)
    ct_vtp, cloud_vtp, ct_vtk, ct_colored = _write_ct_meshes(cfg, out_dir, V, F, N, al, maps, cloud_normals, scalars)
    errors_csv, hist_csv = _write_ct_csvs(cfg, out_dir, al, maps)
    return _CtFiles(aligned_cloud=aligned_cloud, aligned_surface=aligned_surface, ct_vtk=ct_vtk, ct_vtp=ct_vtp,
                    cloud_vtp=cloud_vtp, errors_csv=errors_csv, hist_csv=hist_csv, colored=colored + ct_colored)


def _ct_metrics(cfg, reg: dict | None, scale: float, maps: _ErrorMaps, cloud_data: PlyData, centres: np.ndarray,
                path_ct: np.ndarray, frag: dict | None, extra: dict | None) -> dict:
    """The contents of ``metrics.json`` of the CT report (extra metrics merged in)."""
    maxd = float(cfg.max_distance_mm)
    dm, cm = maps.dm, maps.cm
    metrics = {
        "mode": "ct",
        "units": "mm",
        "frame": "CT",
        "mean_mm": dm["mean_mm"], "median_mm": dm["median_mm"], "rms_mm": dm["rms_mm"], "p95_mm": dm["p95_mm"],
        "max_mm": dm["max_mm"], "inlier_fraction": dm["inlier_fraction"],
        "coverage_percent": cm["coverage_percent"], "scale": scale,
        "measured": {
            "cloud_to_ct": "each point of the dense cloud, mapped into the CT frame by T_ct_from_cloud, to its closest "
                           "point on the CT mesh; mm. mean/median/p95/max are of |d|, rms of d.",
            "coverage": "each CT vertex to its nearest reconstruction point (cloud, CT frame), capped at "
                        f"{maxd} mm; coverage_percent = area share of the CT mesh within "
                        f"{cfg.coverage_threshold_mm} mm.",
            "surface_to_ct": "each vertex of the Poisson surface, mapped by T_ct_from_cloud, to the CT mesh; mm.",
            "transform": "T_ct_from_cloud from registration.json (similarity, scale included)" if reg is not None
                         else "none: the cloud was taken as already in CT mm",
        },
        "sign_convention": SIGN_CONVENTION,
        "max_distance_mm": maxd,
        "signed_color_range_mm": maps.crange,
        "cloud_to_ct": dm,
        "coverage": cm,
        "surface_to_ct": maps.sm,
        "reconstruction": {**cloud_statistics(cloud_data.vertices, "sfm_units"),
                           "n_cameras": int(len(centres)),
                           "camera_path_length_mm": path_length(path_ct) if len(centres) else None},
        "registration": None if reg is None else {
            k: reg.get(k) for k in ("scale", "rms_mm", "inlier_fraction", "inlier_threshold_mm", "success",
                                    "confidence", "converged", "reason", "failure_reason", "relative_rms")
            if k in reg
        } | {"n_iterations": len(reg.get("history") or []),
             "T_ct_from_cloud": np.asarray(reg["T_ct_from_cloud"]).tolist()},
        "registration_success": None if reg is None else reg.get("success"),
        "histogram": {"quantity": "signed_distance_mm", "bin_mm": cfg.histogram_bin_mm, "range_mm": [-maxd, maxd]},
    }
    if frag is not None:
        n_ok = sum(bool(r.get("success")) for r in frag["rows"])
        metrics["fragments_registered"] = f"{n_ok} of {len(frag['rows'])}"
        metrics["fragments"] = frag["rows"]
        metrics["merged"] = frag["merged"]
        metrics["placement"] = frag["placement"]
        metrics["measured"]["fragments"] = (
            "the main numbers are of fragment 0 (the largest SfM model); each further fragment is registered "
            "on its own; 'merged' = the fragments that registered, together: distances of their points to the CT "
            "and the CT area they cover")
    _merge_extra(metrics, extra)
    return metrics


def _ct_pngs(cfg, out_dir: Path, V, F, al: _Aligned, maps: _ErrorMaps, history: list) -> list[tuple[Path, str]]:
    """Render the CT report's PNGs: histogram, coverage and cloud error per view, registration history."""
    from pipeline.report import render as R

    maxd = float(cfg.max_distance_mm)
    crange = maps.crange
    pts, path_ct = al.pts, al.path
    pngs: list[tuple[Path, str]] = []
    vp, fp, valp = decimate(V, F, cfg.png_max_faces, {"cov": maps.coverage})
    sub = subsample_indices(len(pts), cfg.png_max_points, 0)
    views = R.view_directions(V, cfg.png_views)
    pngs.append((R.plot_histogram(out_dir / "histogram.png", maps.hist, xlabel="signed distance to CT (mm)",
                                  threshold=cfg.inlier_threshold_mm, title="cloud to CT"), "signed distance histogram"))
    for i, view in enumerate(views):
        pngs.append((R.render_scene(out_dir / f"coverage_view{i}.png", view=view,
                                    mesh=(vp, fp, R.colormap_rgb(valp["cov"], COVERAGE_CMAP[0], 0, maxd)),
                                    path_points=path_ct, colorbar=(COVERAGE_CMAP[0], 0, maxd, "coverage distance (mm)"),
                                    title=f"CT coverage, view {i}", size_px=cfg.png_size_px),
                     f"CT coverage distance, view {i}"))
        pngs.append((R.render_scene(out_dir / f"cloud_error_view{i}.png", view=view,
                                    points=(pts[sub], maps.cloud_rgb[sub]), path_points=path_ct,
                                    colorbar=(SIGNED_CMAP[0], -crange, crange, "signed distance (mm)"),
                                    title=f"cloud signed distance, view {i}", size_px=cfg.png_size_px),
                     f"cloud signed distance to CT, view {i}"))
    hist_png = R.plot_history(out_dir / "registration_history.png", history) if history else None
    if hist_png is not None:
        pngs.append((hist_png, "registration history"))
    return pngs


def _ct_figure_3d(cfg, V, F, surf_data: PlyData | None, centres, names, al: _Aligned, maps: _ErrorMaps,
                  frag: dict | None) -> dict:
    """The interactive 3-D view of the CT report: CT coverage/error, cloud, surface, path or fragments."""
    from pipeline.report import html as H

    maxd = float(cfg.max_distance_mm)
    crange = maps.crange
    pts = al.pts
    vh, fh_, valh = decimate(V, F, cfg.html_max_faces, {"cov": maps.coverage, "err_rgb": _rgb8(maps.err_rgb)})
    subh = subsample_indices(len(pts), cfg.html_max_points, 0)
    surf_fig = None
    if al.surf_pts is not None:
        sv, sf, sval = decimate(al.surf_pts, surf_data.faces, cfg.html_max_faces // 2, {"d": maps.surf_signed})
        surf_fig = dict(vertices=sv, faces=sf, values=sval["d"], cmin=-crange, cmax=crange, colorscale=SIGNED_CMAP[1],
                        label="surface (signed distance)")
    return H.figure_3d(
        mesh=dict(vertices=vh, faces=fh_, values=valh["cov"], cmin=0.0, cmax=maxd, colorscale=COVERAGE_CMAP[1],
                  label="CT coverage (mm)", alt_colors=valh["err_rgb"],
                  alt_label="CT signed error (cloud colour scale; grey: no point)"),
        cloud=dict(points=pts[subh], values=maps.signed[subh], cmin=-crange, cmax=crange, colorscale=SIGNED_CMAP[1],
                   label="signed distance (mm)", name=f"cloud ({len(subh)} of {len(pts)} points)"),
        surface=surf_fig, path=dict(centres=al.path, names=names) if len(centres) and frag is None else None,
        fragments=frag["figs"] if frag is not None else None,
    )


def _ct_page(cfg, reg: dict | None, scale: float, n_ct_vertices: int, al: _Aligned, maps: _ErrorMaps,
             metrics: dict, frag: dict | None, fig3d, history: list, pngs: list[tuple[Path, str]],
             extra: dict | None) -> str:
    """The HTML page of the CT report (a failed registration flagged in its subtitle and the log)."""
    from pipeline.report import html as H

    maxd = float(cfg.max_distance_mm)
    dm, cm = maps.dm, maps.cm
    fighist = H.figure_histogram(maps.hist, xlabel="signed distance to CT (mm)", threshold=cfg.inlier_threshold_mm,
                                 title="Cloud to CT, signed distance")
    hist_fig = H.figure_history(history) if history else None
    failed = reg is not None and reg.get("success") is False
    if failed:
        log.warning("registration.json says the registration failed (%s); the error map is not meaningful",
                    reg.get("failure_reason") or reg.get("reason") or "no reason given")
    what = "REGISTRATION FAILED" if frag is None else "FRAGMENT 0 REGISTRATION FAILED"
    return H.build_html(
        title="endorecon report: reconstruction vs CT",
        subtitle=(f"{what} ({reg.get('failure_reason') or reg.get('reason') or 'no reason given'}): "
                  "distances below are not meaningful. " if failed else "")
                 + (f"fragments registered: {metrics['fragments_registered']}; " if frag is not None else "")
                 + f"{len(al.pts)} points, {n_ct_vertices} CT vertices; CT frame, mm; scale {scale:.4g}; "
                 f"RMS {dm['rms_mm']:.3g} mm, coverage {cm['coverage_percent']:.1f} %",
        alert=failed,
        fig3d=fig3d, fighist=fighist, metrics=metrics,
        main_keys=["mean_mm", "median_mm", "rms_mm", "p95_mm", "max_mm", "inlier_fraction", "coverage_percent",
                   "scale", "registration_success", "fragments_registered", "frame", "units"],
        sections=[_fragment_section(frag)] if frag is not None else (),
        history=hist_fig, pngs=pngs,
        notes=[f"{k}: {v}" for k, v in metrics["measured"].items()] + [SIGN_CONVENTION,
               f"Colours: cloud red = lumen side, green = on the wall, blue = behind it (+-{maps.crange} mm);"
               " CT dark = covered, yellow = "
               f">= {maxd} mm from any point. In the 3-D view the CT is decimated to <= {cfg.html_max_faces} faces "
               f"and the cloud subsampled to <= {cfg.html_max_points} points."],
        extra=extra,
    )


def _run_ct(cfg, out_dir, cloud_data: PlyData, surf_data, centres, names, reg, ct: PlyData, ct_path, extra,
            reg_dir: Path | None = None, run_dirs=None):
    """The report against a CT mesh: error maps, their files, metrics, PNGs and the page."""
    scale = float(reg["scale"]) if reg is not None else 1.0
    V, F = ct.vertices, ct.faces
    N = _ct_normals(ct, ct_path)
    al = _align(reg, cloud_data, surf_data, centres)
    maps = _ct_error_maps(cfg, V, F, N, al)
    files = _write_ct_files(cfg, out_dir, cloud_data, surf_data, V, F, N, al, maps)
    frag = (_ct_fragments(cfg, reg, reg_dir, run_dirs, V, F, N, maps.tree, maps.areas, al.pts, maps.signed, al.path)
            if reg else None)
    metrics = _ct_metrics(cfg, reg, scale, maps, cloud_data, centres, al.path, frag, extra)
    history = (reg or {}).get("history") or []
    pngs = _ct_pngs(cfg, out_dir, V, F, al, maps, history)
    fig3d = _ct_figure_3d(cfg, V, F, surf_data, centres, names, al, maps, frag)
    page = _ct_page(cfg, reg, scale, len(V), al, maps, metrics, frag, fig3d, history, pngs, extra)
    report_html, metrics_json = _write_page(out_dir, page, metrics)
    dm, cm = maps.dm, maps.cm
    return ReportResult(
        out_dir=out_dir, report_html=report_html, metrics_json=metrics_json, histogram_csv=files.hist_csv, mode="ct",
        aligned_cloud_ply=files.aligned_cloud, aligned_surface_ply=files.aligned_surface, ct_vtk=files.ct_vtk,
        ct_vtp=files.ct_vtp, cloud_vtp=files.cloud_vtp, errors_csv=files.errors_csv,
        colored_plys=files.colored, pngs=[p for p, _ in pngs], rms_mm=dm["rms_mm"], median_mm=dm["median_mm"],
        p95_mm=dm["p95_mm"], inlier_fraction=dm["inlier_fraction"], coverage_percent=cm["coverage_percent"],
    )


# ---------------------------------------------------------------------------------------------- reconstruction only


@dataclass
class _Quantity:
    """The per-point quantity that colours a cloud without colours and fills the histogram."""

    values: np.ndarray
    name: str
    lo: float
    hi: float
    bin_w: float
    hist: object


def _cloud_colour_quantity(cloud_data: PlyData, pts: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, str]:
    for k in ("confidence", "quality", "scalar_confidence"):
        if k in cloud_data.scalars:
            return cloud_data.scalars[k], k
    if len(centres):
        from scipy.spatial import cKDTree

        d, _ = cKDTree(centres).query(pts)
        return d, "depth_to_nearest_camera"
    return np.linalg.norm(pts - pts.mean(axis=0), axis=1), "distance_to_centroid"


def _histogram_quantity(cloud_data: PlyData, al: _Aligned) -> _Quantity:
    """The quantity of the histogram, its 1-99 % range and its 60-bin histogram."""
    q, qname = _cloud_colour_quantity(cloud_data, al.pts, al.path)
    lo, hi = float(np.percentile(q, 1)), float(np.percentile(q, 99))
    if not hi > lo:
        lo, hi = float(q.min()), float(q.min()) + 1.0
    bin_w = (hi - lo) / 60.0
    return _Quantity(values=q, name=qname, lo=lo, hi=hi, bin_w=bin_w, hist=histogram(q, lo, hi, bin_w))


def _reconstruction_metrics(cloud_data: PlyData, surf_data: PlyData | None, centres, reg: dict | None,
                            al: _Aligned, q: _Quantity, units: str, extra: dict | None) -> dict:
    """The contents of ``metrics.json`` of the reconstruction-only report (extra metrics merged in)."""
    qname = q.name
    key_units = "mm" if reg is not None else "sfm_units"
    metrics = {
        "mode": "reconstruction_only",
        "units": units,
        "frame": "CT (registration given, no CT mesh)" if reg is not None else "SfM (arbitrary scale)",
        "scale": float(reg["scale"]) if reg is not None else None,
        "measured": {
            "reconstruction": "no CT mesh: statistics of the reconstruction alone, no error against a reference",
            "histogram": f"{qname} of the cloud points "
                         f"({'from the cloud PLY' if qname in cloud_data.scalars else units})",
        },
        "reconstruction": {
            **cloud_statistics(al.pts, key_units),
            "has_colors": cloud_data.colors is not None,
            "has_normals": cloud_data.normals is not None,
            "scalar_properties": sorted(cloud_data.scalars),
            "n_cameras": int(len(centres)),
            f"camera_path_length_{key_units}": path_length(al.path),
            "surface_vertices": int(len(surf_data.vertices)) if surf_data is not None else None,
            "surface_faces": int(len(surf_data.faces)) if surf_data is not None else None,
        },
        "histogram": {"quantity": qname, "range": [q.lo, q.hi], "bin": q.bin_w},
    }
    _merge_extra(metrics, extra)
    return metrics


def _decimated_surface(al: _Aligned, surf_data: PlyData, max_faces: int):
    """(vertices, faces, per-vertex 0-255 colours or None) of the aligned surface decimated to ``max_faces``."""
    sv, sf, sc = decimate(al.surf_pts, surf_data.faces, max_faces,
                          {"c": surf_data.colors} if surf_data.colors is not None else None)
    return sv, sf, sc.get("c")


def _reconstruction_pngs(cfg, out_dir: Path, cloud_data: PlyData, surf_data: PlyData | None, al: _Aligned,
                         q: _Quantity) -> list[tuple[Path, str]]:
    """Render the reconstruction-only PNGs: histogram, cloud and surface per view."""
    from pipeline.report import render as R

    pts, path_pts = al.pts, al.path
    if cloud_data.colors is not None:
        rgb = cloud_data.colors.astype(np.float64) / 255.0
        colour_label = None
    else:
        rgb = R.colormap_rgb(q.values, "viridis", q.lo, q.hi)
        colour_label = ("viridis", q.lo, q.hi, q.name)
    pngs: list[tuple[Path, str]] = []
    pngs.append((R.plot_histogram(out_dir / "histogram.png", q.hist, xlabel=q.name, title="reconstruction"),
                 f"histogram of {q.name}"))
    sub = subsample_indices(len(pts), cfg.png_max_points, 0)
    views = R.view_directions(pts, cfg.png_views)
    if surf_data is not None:  # the same decimated surface in every view
        sv, sf, sc = _decimated_surface(al, surf_data, cfg.png_max_faces)
        srgb = sc.astype(np.float64) / 255.0 if sc is not None else np.full((len(sv), 3), 0.78)
    for i, view in enumerate(views):
        pngs.append((R.render_scene(out_dir / f"cloud_view{i}.png", view=view, points=(pts[sub], rgb[sub]),
                                    path_points=path_pts, colorbar=colour_label, title=f"cloud, view {i}",
                                    size_px=cfg.png_size_px, frame_quantile=0.005), f"cloud, view {i}"))
        if surf_data is not None:
            pngs.append((R.render_scene(out_dir / f"surface_view{i}.png", view=view, mesh=(sv, sf, srgb),
                                        path_points=path_pts, title=f"surface, view {i}", size_px=cfg.png_size_px),
                         f"surface, view {i}"))
    return pngs


def _reconstruction_page(cfg, cloud_data: PlyData, surf_data: PlyData | None, centres, names, al: _Aligned,
                         q: _Quantity, metrics: dict, pngs: list[tuple[Path, str]], units: str,
                         extra: dict | None) -> str:
    """The HTML page of the reconstruction-only report (3-D view framed on the central 99 % of the cloud)."""
    from pipeline.report import html as H

    pts, path_pts = al.pts, al.path
    subh = subsample_indices(len(pts), cfg.html_max_points, 0)
    surf_fig = None
    if surf_data is not None:
        sv, sf, sc = _decimated_surface(al, surf_data, cfg.html_max_faces)
        surf_fig = dict(vertices=sv, faces=sf, colors=sc, label="surface")
    cloud_fig = dict(points=pts[subh], name=f"cloud ({len(subh)} of {len(pts)} points)")
    if cloud_data.colors is not None:
        cloud_fig["colors"] = cloud_data.colors[subh]
    else:
        cloud_fig.update(values=q.values[subh], cmin=q.lo, cmax=q.hi, colorscale="Viridis", label=q.name)
    lo3, hi3, n_out = robust_frame(pts, path_pts if len(centres) else None)
    fig3d = H.figure_3d(cloud=cloud_fig, surface=surf_fig,
                        path=dict(centres=path_pts, names=names) if len(centres) else None, title_units=units,
                        frame=(lo3, hi3))
    fighist = H.figure_histogram(q.hist, xlabel=q.name, title=f"Reconstruction: {q.name}")
    rec = metrics["reconstruction"]
    return H.build_html(
        title="endorecon report: reconstruction (no CT)",
        subtitle=f"{len(pts)} points, {len(centres)} cameras; {metrics['frame']}, {units}",
        fig3d=fig3d, fighist=fighist, metrics=metrics,
        main_keys=["mode", "frame", "units", "scale"],
        history=None, pngs=pngs,
        notes=[f"{k}: {v}" for k, v in metrics["measured"].items()] + [
            "No CT mesh was given (run with --ct to measure errors); the cloud is shown in its own colours "
            "(or coloured by the histogram quantity when it has none).",
            f"The 3-D view frames the central 99 % of the cloud along each axis (and the camera path); "
            f"{n_out} stray points outside it are not drawn there (they are in the PLY files)."],
        extra={"reconstruction": rec, **(extra or {})},
    )


def _run_reconstruction_only(cfg, out_dir, cloud_data: PlyData, surf_data, centres, names, reg, extra, run_dirs=None):
    """The report without a CT mesh: statistics, PNGs and the page of the reconstruction alone."""
    units = "mm" if reg is not None else "SfM units"
    al = _align(reg, cloud_data, surf_data, centres)
    q = _histogram_quantity(cloud_data, al)
    hist_csv = _write_histogram_csv(out_dir / "histogram.csv", q.name, q.hist)
    metrics = _reconstruction_metrics(cloud_data, surf_data, centres, reg, al, q, units, extra)
    pngs = _reconstruction_pngs(cfg, out_dir, cloud_data, surf_data, al, q)
    if run_dirs is not None:
        from pipeline.report.reconstruction import reconstruction_panels

        frag_pngs, frag_metrics = reconstruction_panels(out_dir, run_dirs, cloud_data.scalars)
        pngs += frag_pngs
        metrics["reconstruction"].update(frag_metrics)
    page = _reconstruction_page(cfg, cloud_data, surf_data, centres, names, al, q, metrics, pngs, units, extra)
    report_html, metrics_json = _write_page(out_dir, page, metrics)
    return ReportResult(out_dir=out_dir, report_html=report_html, metrics_json=metrics_json, histogram_csv=hist_csv,
                        mode="reconstruction_only", pngs=[p for p, _ in pngs])
