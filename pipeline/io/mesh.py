"""The one surface-mesh reader of every command: STL, OBJ, OFF (trimesh), PLY (the one PLY reader) and
VTK legacy / VTP XML (own readers), and the unit checks of a CT mesh.

Any of them may be gzipped (``name.stl.gz``). Coordinates are converted to millimetres with
the ``units`` option. Used by the ct, register and report stages (``pipeline.ct.mesh_io.load_ct_mesh``
is this :func:`read_mesh`).
"""

from __future__ import annotations

import base64
import gzip
import io
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.io.ply import read_ply
from pipeline.io.vtk_xml import decode_data_array

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off", ".vtk", ".vtp")

# plausible size (largest bounding-box side, mm) of an airway segment in a CT
_MIN_PLAUSIBLE_MM = 2.0
_SMALL_MM = 30.0
_LARGE_MM = 1000.0
_MAX_PLAUSIBLE_MM = 5000.0


def check_units(extent_mm: np.ndarray, units: str, name: str) -> list[str]:
    """Raise on an impossible airway size, return warnings for a suspicious one."""
    size = float(np.max(extent_mm))
    if size < _MIN_PLAUSIBLE_MM:
        factor = {"mm": "metres; pass --units m", "cm": "metres; pass --units m", "m": "far too small even in metres"}[units]
        raise InputError(f"{name}: the mesh spans only {size:.3g} mm with --units {units}; looks like {factor}")
    if size > _MAX_PLAUSIBLE_MM:
        raise InputError(f"{name}: the mesh spans {size:.4g} mm with --units {units}; too large for an airway: "
                         "looks like a smaller unit read with a larger one; pass --units cm or --units mm")
    if size < _SMALL_MM:
        return [f"{name}: spans only {size:.3g} mm with --units {units}; if this is a whole airway it looks like centimetres (pass --units cm)"]
    if size > _LARGE_MM:
        return [f"{name}: spans {size:.4g} mm with --units {units}; large for an airway (wrong --units?)"]
    return []


def mesh_suffix(path: Path) -> str:
    """Lower-case suffix without a trailing ``.gz`` ('' when not a mesh)."""
    name = path.name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    suf = Path(name).suffix
    return suf if suf in MESH_SUFFIXES else ""


def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from exc
    if path.name.lower().endswith(".gz"):
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as exc:
            raise InputError(f"{path} is not a valid gzip file ({exc}); decompress or re-export it") from exc
    return data


@dataclass
class SurfaceMesh:
    """A triangle mesh as read from a file, in millimetres."""

    vertices_mm: np.ndarray
    """``(V, 3)`` float64."""
    faces: np.ndarray
    """``(F, 3)`` int64."""
    normals: np.ndarray | None = None
    """``(V, 3)`` vertex normals stored in the file (a PLY's ``nx ny nz``, e.g. ``ct_mesh.ply``'s
    into the lumen); None when it has none."""


def read_mesh(path: str | Path, units: str = "mm") -> tuple[np.ndarray, np.ndarray]:
    """Read a surface mesh and return ``(vertices_mm (V,3) float64, faces (F,3) int64)``.

    Polygons with more than three corners are fan-triangulated. No cleaning is done here (see
    :func:`pipeline.ct.clean.clean_mesh`).

    Raises:
        InputError: unknown units or format, unreadable or empty file, non-finite coordinates.
    """
    mesh = read_surface(path, units)
    return mesh.vertices_mm, mesh.faces


def read_surface(path: str | Path, units: str = "mm") -> SurfaceMesh:
    """Read a surface mesh with the vertex normals the file stores (see :func:`read_mesh`).

    PLY goes through the one PLY reader (:func:`pipeline.io.ply.read_ply`), which keeps the normals.
    """
    path = Path(path)
    if units not in UNIT_TO_MM:
        raise InputError(f"unknown units {units!r} for {path}; use one of mm, cm, m")
    if not path.is_file():
        raise InputError(f"CT mesh {path} not found; check the path")
    suf = mesh_suffix(path)
    if not suf:
        raise InputError(f"{path}: unsupported mesh format; use STL, PLY, OBJ, OFF, VTK or VTP (optionally .gz)")
    data = _read_bytes(path)
    N = None
    try:
        if suf == ".ply":
            ply = read_ply(path, data)
            V, F, N = ply.vertices, (ply.faces if ply.faces is not None else np.zeros((0, 3), np.int64)), ply.normals
        elif suf == ".vtk":
            V, F = _read_vtk_legacy(data)
        elif suf == ".vtp":
            V, F = _read_vtp(data)
        else:
            V, F = _read_trimesh(data, suf[1:])
    except InputError:
        raise
    except Exception as exc:  # parsers raise anything on corrupt files
        raise InputError(f"{path} could not be parsed as {suf[1:].upper()} ({type(exc).__name__}: {exc})") from exc
    V = np.asarray(V, dtype=np.float64).reshape(-1, 3)
    F = np.asarray(F, dtype=np.int64).reshape(-1, 3)
    if len(V) == 0 or len(F) == 0:
        raise InputError(f"{path} contains no triangles; export the airway surface as a triangle mesh")
    if not np.isfinite(V).all():
        raise InputError(f"{path} has {int((~np.isfinite(V)).any(axis=1).sum())} vertices with NaN/inf coordinates; re-export the mesh")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"{path} has faces that index missing vertices; the file is corrupt")
    if N is not None and (N.shape != V.shape or not np.isfinite(N).all()):
        N = None  # unusable normals: the caller falls back to the winding
    return SurfaceMesh(V * UNIT_TO_MM[units], F, N)


def _read_trimesh(data: bytes, file_type: str):
    import trimesh

    m = trimesh.load(io.BytesIO(data), file_type=file_type, process=False, force="mesh")
    return np.asarray(m.vertices), np.asarray(m.faces)


def _fan(cells: list[np.ndarray]) -> np.ndarray:
    tris = []
    for c in cells:
        for k in range(1, len(c) - 1):
            tris.append((c[0], c[k], c[k + 1]))
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def _read_vtk_legacy(data: bytes):
    """VTK legacy POLYDATA (ASCII or BINARY): POINTS and POLYGONS / TRIANGLE_STRIPS."""
    head = data[:1024].decode("latin-1").splitlines()
    if len(head) < 4 or not head[0].startswith("# vtk DataFile"):
        raise InputError("not a VTK legacy file (missing '# vtk DataFile' header)")
    binary = head[2].strip().upper() == "BINARY"
    pos = 0
    lines = []
    for _ in range(4):
        end = data.index(b"\n", pos)
        lines.append(data[pos:end].decode("latin-1").strip())
        pos = end + 1
    if "POLYDATA" not in lines[3].upper():
        raise InputError(f"VTK dataset {lines[3]!r} is not POLYDATA; save the surface as polydata")
    points = None
    cells: list[np.ndarray] = []
    dtypes = {"float": ">f4", "double": ">f8", "int": ">i4", "vtktypeint64": ">i8", "long": ">i8"}

    def next_line():
        nonlocal pos
        while pos < len(data):
            end = data.find(b"\n", pos)
            end = len(data) if end < 0 else end
            line = data[pos:end].decode("latin-1").strip()
            pos = end + 1
            if line:
                return line
        return None

    def read_numbers(n, dtype):
        nonlocal pos
        if binary:
            dt = np.dtype(dtypes.get(dtype.lower(), ">f4"))
            arr = np.frombuffer(data, dtype=dt, count=n, offset=pos)
            pos += n * dt.itemsize
            return arr.astype(np.float64 if dt.kind == "f" else np.int64)
        vals: list[str] = []
        while len(vals) < n:
            line = next_line()
            if line is None:
                raise InputError("VTK file ends early")
            vals += line.split()
        return np.array(vals[:n], dtype=np.float64)

    while (line := next_line()) is not None:
        tok = line.split()
        key = tok[0].upper()
        if key == "POINTS":
            n = int(tok[1])
            points = read_numbers(3 * n, tok[2]).reshape(n, 3)
        elif key in ("POLYGONS", "TRIANGLE_STRIPS"):
            n, size = int(tok[1]), int(tok[2])
            nxt = data[pos:pos + 40].decode("latin-1", "replace").split()
            if nxt and nxt[0] == "OFFSETS":  # VTK >= 5.1 layout
                dt = next_line().split()[1]
                offsets = read_numbers(n, dt).astype(np.int64)
                dt = next_line().split()[1]
                conn = read_numbers(size, dt).astype(np.int64)
                polys = [conn[a:b] for a, b in zip(offsets[:-1], offsets[1:])]
            else:
                flat = read_numbers(size, "int").astype(np.int64)
                polys, i = [], 0
                while i < len(flat):
                    k = int(flat[i])
                    polys.append(flat[i + 1:i + 1 + k])
                    i += k + 1
            if key == "TRIANGLE_STRIPS":
                for s in polys:
                    for k in range(len(s) - 2):
                        cells.append(s[[k, k + 1, k + 2]] if k % 2 == 0 else s[[k + 1, k, k + 2]])
            else:
                cells += polys
        elif key in ("POINT_DATA", "CELL_DATA"):
            break
        elif key in ("VERTICES", "LINES"):
            n, size = int(tok[1]), int(tok[2])
            read_numbers(size, "int")
    if points is None:
        raise InputError("VTK file has no POINTS")
    return points, _fan(cells)


def _read_vtp(data: bytes):
    """VTK XML PolyData (ascii, inline base64 binary or raw appended data; not compressed)."""
    appended = None
    m = re.search(rb"<AppendedData[^>]*>\s*_", data)
    if m:
        end = data.rfind(b"</AppendedData>")
        appended = data[m.end(): end]
        if b'encoding="base64"' in m.group(0):
            appended = base64.b64decode(b"".join(appended.split()))
        data = data[: m.start()] + b"</VTKFile>"
    root = ET.fromstring(data)
    if root.get("compressor"):
        raise InputError("compressed VTP is not supported; save it uncompressed or as PLY/STL")
    header = "<u8" if root.get("header_type") == "UInt64" else "<u4"
    piece = root.find("./PolyData/Piece")
    if piece is None:
        raise InputError("VTP file has no PolyData/Piece")
    pts = decode_data_array(piece.find("./Points/DataArray"), appended, header).astype(np.float64).reshape(-1, 3)
    polys = piece.find("./Polys")
    if polys is None:
        raise InputError("VTP file has no Polys (triangles)")
    arrays = {a.get("Name"): a for a in polys.findall("DataArray")}
    conn = decode_data_array(arrays["connectivity"], appended, header).astype(np.int64)
    offs = decode_data_array(arrays["offsets"], appended, header).astype(np.int64)
    starts = np.concatenate([[0], offs[:-1]])
    return pts, _fan([conn[a:b] for a, b in zip(starts, offs)])
