"""The ct stage's mesh files: reading is :mod:`pipeline.io.mesh` (every command's one mesh reader),
writing ``ct_mesh.ply`` is :func:`pipeline.io.ply.write_mesh_f64`; the names below stay for their callers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.io.mesh import MESH_SUFFIXES, UNIT_TO_MM, mesh_suffix
from pipeline.io.mesh import read_mesh as load_ct_mesh
from pipeline.io.ply import write_mesh_f64

__all__ = ["MESH_SUFFIXES", "UNIT_TO_MM", "load_ct_mesh", "mesh_suffix", "save_mesh_ply"]


def save_mesh_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Write a binary PLY (double precision) with optional vertex normals to ``path`` (atomically).

    The one writer is :func:`pipeline.io.ply.write_mesh_f64`; this name stays for its callers.
    """
    write_mesh_f64(path, vertices, faces, normals)
