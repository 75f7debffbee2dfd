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


def _vtp_array(name: str | None, values: np.ndarray, vtk_type: str, components: int) -> str:
    """One inline binary DataArray: base64 of (uint64 byte count + little-endian data)."""
    import base64

    raw = np.ascontiguousarray(values).tobytes()
    blob = base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")
    attr = f' Name="{name}"' if name else ""
    return (f'<DataArray type="{vtk_type}"{attr} NumberOfComponents="{components}" format="binary">'
            f"{blob}</DataArray>\n")


def write_vtp_polydata(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    *,
    point_scalars: dict[str, np.ndarray] | None = None,
    normals: np.ndarray | None = None,
) -> Path:
    """Write a triangle mesh, or a point cloud (``faces=None``: one vertex cell per point), with
    per-point scalars as VTK XML PolyData (``.vtp``, inline base64 binary), atomically.

    Float scalars are float32 (NaN kept: ParaView shows it as the NaN colour); positions are
    float64 so that CT coordinates far from the origin keep their precision.
    """
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    n = len(vertices)
    if faces is not None:
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        cells_tag, conn, offsets = "Polys", faces.reshape(-1), np.arange(1, len(faces) + 1, dtype=np.int64) * 3
        n_verts, n_polys = 0, len(faces)
    else:
        cells_tag, conn, offsets = "Verts", np.arange(n, dtype=np.int64), np.arange(1, n + 1, dtype=np.int64)
        n_verts, n_polys = n, 0
    parts = ['<?xml version="1.0"?>\n',
             '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n',
             "<PolyData>\n",
             f'<Piece NumberOfPoints="{n}" NumberOfVerts="{n_verts}" NumberOfLines="0" NumberOfStrips="0" '
             f'NumberOfPolys="{n_polys}">\n']
    names = list((point_scalars or {}).keys())
    attrs = (f' Scalars="{names[0]}"' if names else "") + (' Normals="Normals"' if normals is not None else "")
    parts.append(f"<PointData{attrs}>\n")
    for name, values in (point_scalars or {}).items():
        parts.append(_vtp_array(name, np.asarray(values, np.float64).reshape(n).astype("<f4"), "Float32", 1))
    if normals is not None:
        parts.append(_vtp_array("Normals", np.asarray(normals, np.float64).reshape(n, 3).astype("<f4"), "Float32", 3))
    parts.append("</PointData>\n<Points>\n")
    parts.append(_vtp_array("Points", vertices.astype("<f8"), "Float64", 3))
    parts.append(f"</Points>\n<{cells_tag}>\n")
    parts.append(_vtp_array("connectivity", conn.astype("<i8"), "Int64", 1))
    parts.append(_vtp_array("offsets", offsets.astype("<i8"), "Int64", 1))
    parts.append(f"</{cells_tag}>\n</Piece>\n</PolyData>\n</VTKFile>\n")
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="ascii") as fh:
            fh.write("".join(parts))
    return Path(path)
