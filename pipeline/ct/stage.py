"""The ``ct`` stage: a CT mesh or volume -> ``ct_mesh.ply`` (mm, cleaned, normals into the lumen)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.ct.clean import clean_mesh
from pipeline.ct.config import CtConfig
from pipeline.ct.mesh_io import UNIT_TO_MM, load_ct_mesh, mesh_suffix, save_mesh_ply
from pipeline.ct.volume import LABEL_LEVEL, extract_airway, is_volume, label_map_as_hu, orient_into_air, read_volume
from pipeline.errors import InputError
from pipeline.io.mesh import check_units
from pipeline.io_utils import atomic_path, write_json
from pipeline.log import get_logger
from pipeline.mesh_utils import decimate, vertex_normals

log = get_logger(__name__)


@dataclass
class CtResult:
    """Outputs of the ``ct`` stage."""

    mesh: Path
    """``ct_mesh.ply``: triangle mesh in mm with vertex normals into the lumen."""
    summary: Path
    """``ct.json``."""
    source_kind: str
    """'mesh' or 'volume'."""
    n_vertices: int
    n_faces: int
    extent_mm: list[float]
    """Bounding-box size (mm)."""
    warnings: list[str] = field(default_factory=list)


def _load_meshes(cfg: CtConfig, sources: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    verts, faces, off = [], [], 0
    for src in sources:
        V, F = load_ct_mesh(src, cfg.units)
        verts.append(V)
        faces.append(F + off)
        off += len(V)
    return np.vstack(verts), np.vstack(faces)


def run(cfg: CtConfig, *, source: Path | list[Path], out_dir: Path) -> CtResult:
    """Build the CT target mesh from mesh files (concatenated) or one CT volume.

    Writes ``out_dir/ct_mesh.ply`` (mm, cleaned, vertex normals into the lumen) and
    ``out_dir/ct.json`` (source kind, units, extent_mm, counts, threshold, warnings).

    Raises:
        InputError: missing/unreadable/empty input, NaNs, non-manifold beyond repair,
            implausible units, no air in a volume.
    """
    t0 = time.perf_counter()
    sources = [Path(s) for s in (source if isinstance(source, (list, tuple)) else [source])]
    if not sources:
        raise InputError("no CT source given; pass a mesh (STL/PLY/OBJ/VTK/VTP) or a volume (NIfTI/NRRD/MHA/DICOM folder)")
    if cfg.units not in UNIT_TO_MM:
        raise InputError(f"unknown units {cfg.units!r}; use one of mm, cm, m")
    for s in sources:
        if not s.exists():
            raise InputError(f"CT source {s} not found; check the path")
    out_dir = Path(out_dir)
    warnings: list[str] = []
    summary: dict = {"sources": [str(s) for s in sources]}
    vol_sources = [s for s in sources if is_volume(s) and not mesh_suffix(s)]
    name = sources[0].name if len(sources) == 1 else f"{len(sources)} CT meshes"
    if vol_sources:
        if len(sources) != 1:
            raise InputError("pass one CT volume (file or DICOM folder), or one or more mesh files, not a mix")
        img = read_volume(sources[0])
        try:
            img, label_info = label_map_as_hu(img, cfg.volume_kind, cfg.label)
            if label_info is not None:
                log.info("CT volume %s is a label map (labels %s): the airway is label %d", sources[0].name,
                         label_info["labels"], label_info["label"])
            V, F, info, warnings = extract_airway(
                img, threshold_hu=LABEL_LEVEL if label_info else cfg.threshold_hu,
                hu_offset="none" if label_info else cfg.hu_offset, seed_point_mm=cfg.seed_point_mm,
                min_air_voxels=cfg.min_air_voxels, smoothing_iterations=cfg.smoothing_iterations,
                target_triangles=cfg.target_triangles, whole_air=label_info is not None,
            )
        except InputError as exc:  # name the file the problem is in
            raise InputError(f"CT volume {sources[0]}: {exc}") from exc
        if label_info is not None:
            info["label_map"] = label_info
        V, F, cinfo = clean_mesh(V, F, max_nonmanifold_fraction=cfg.max_nonmanifold_fraction, name=name, orient=False)
        F, flipped = orient_into_air(img, V, F, info["threshold"], cinfo.pop("labels"))
        cinfo["flipped_components"] = flipped
        summary.update(source_kind="volume", units="mm", threshold=info["threshold"], threshold_hu=cfg.threshold_hu, volume=info)
        kind = "volume"
    else:
        unknown = [s for s in sources if not mesh_suffix(s)]
        if unknown:
            raise InputError(f"{unknown[0]}: unknown CT format; use STL/PLY/OBJ/OFF/VTK/VTP meshes or NIfTI/NRRD/MHA/DICOM volumes")
        V, F = _load_meshes(cfg, sources)
        if cfg.target_triangles and len(F) > cfg.target_triangles:
            V, F, _ = decimate(V, F, cfg.target_triangles)
        V, F, cinfo = clean_mesh(V, F, max_nonmanifold_fraction=cfg.max_nonmanifold_fraction, orient_rays=cfg.orient_rays, name=name)
        cinfo.pop("labels")
        summary.update(source_kind="mesh", units=cfg.units, threshold=None)
        kind = "mesh"
    extent = V.max(axis=0) - V.min(axis=0)
    if kind == "mesh":  # a volume's spacing is in mm by definition
        warnings += check_units(extent, summary["units"], name)
    for w in warnings:
        log.warning(w)
    N = vertex_normals(V, F)
    mesh_path = out_dir / "ct_mesh.ply"
    with atomic_path(mesh_path) as tmp:
        save_mesh_ply(tmp, V, F, N)
    summary.update(
        extent_mm=extent.tolist(),
        n_vertices=int(len(V)),
        n_faces=int(len(F)),
        cleaning=cinfo,
        normals="into the lumen (air side)",
        warnings=warnings,
        seconds=time.perf_counter() - t0,
    )
    summary_path = write_json(out_dir / "ct.json", summary)
    log.info("CT mesh: %d vertices, %d faces, extent %s mm (%s)", len(V), len(F), np.round(extent, 1).tolist(), kind)
    return CtResult(mesh_path, summary_path, kind, int(len(V)), int(len(F)), extent.tolist(), warnings)
