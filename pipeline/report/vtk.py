"""Legacy VTK PolyData writer (binary), opened by ParaView and 3D Slicer without any plugin.

The format (``# vtk DataFile Version 3.0``, big-endian binary arrays) is the oldest one every VTK
reader understands. 3D Slicer reads coordinates of a ``.vtk`` model as LPS millimetres unless the
title line says ``SPACE=RAS`` (Slicer >= 4.11); the CT stage extracts its mesh in the volume's physical
(ITK, LPS) frame, so the file opens aligned with the CT volume it came from.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.io_utils import atomic_path


def write_vtk_polydata(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    point_scalars: dict[str, np.ndarray] | None = None,
    normals: np.ndarray | None = None,
    title: str = "endorecon mesh (mm)",
) -> Path:
    """Write a triangle mesh with per-vertex scalars as legacy binary VTK, atomically.

    Args:
        vertices: ``(N, 3)`` positions (float32 in the file).
        faces: ``(F, 3)`` triangle indices.
        point_scalars: per-vertex arrays by name (``coverage_distance_mm``), float32, one component.
        normals: ``(N, 3)`` vertex normals stored as the ``Normals`` attribute.
        title: the title line (one line, at most 255 characters).
    """
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    n, f = len(vertices), len(faces)
    title = title.replace("\n", " ")[:255]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(f"# vtk DataFile Version 3.0\n{title}\nBINARY\nDATASET POLYDATA\n".encode("ascii"))
            fh.write(f"POINTS {n} float\n".encode("ascii"))
            fh.write(vertices.astype(">f4").tobytes() + b"\n")
            cells = np.empty((f, 4), ">i4")
            cells[:, 0] = 3
            cells[:, 1:] = faces
            fh.write(f"POLYGONS {f} {4 * f}\n".encode("ascii"))
            fh.write(cells.tobytes() + b"\n")
            if point_scalars or normals is not None:
                fh.write(f"POINT_DATA {n}\n".encode("ascii"))
            for name, values in (point_scalars or {}).items():
                values = np.asarray(values, np.float64).reshape(n)
                fh.write(f"SCALARS {name} float 1\nLOOKUP_TABLE default\n".encode("ascii"))
                fh.write(values.astype(">f4").tobytes() + b"\n")
            if normals is not None:
                fh.write(b"NORMALS Normals float\n")
                fh.write(np.asarray(normals, np.float64).reshape(n, 3).astype(">f4").tobytes() + b"\n")
    return Path(path)
