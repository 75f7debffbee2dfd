"""The one PLY reader/writer of the package; it keeps every vertex property (``distance_mm``, ``confidence``).

Open3D's legacy reader drops custom scalars and its writer cannot add them, so the package reads
and writes PLY itself: ASCII and binary (little/big endian) input, binary little-endian output,
one ``vertex`` element with scalar properties and an optional ``face`` element with a list of
vertex indices (polygons with more than three corners are fan-triangulated on read).

Used by the ct, dense, report and export stages and the phantom (``pipeline.report.ply`` is an
alias kept for old imports).
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.io_utils import atomic_path

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


@dataclass
class PlyData:
    """Vertices ``(N, 3)`` float64, optional triangles ``(F, 3)`` int64 and every other vertex property.

    ``normals`` ``(N, 3)`` and ``colors`` ``(N, 3)`` uint8 are filled from ``nx/ny/nz`` and
    ``red/green/blue`` (or ``r/g/b``) when present; ``scalars`` holds the remaining vertex properties
    by name (e.g. ``distance_mm``, ``confidence``) as 1-D arrays.
    """

    vertices: np.ndarray
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    scalars: dict[str, np.ndarray] = field(default_factory=dict)


def _parse_header(fh, path: Path):
    first = fh.readline()
    if first.strip() != b"ply":
        raise InputError(f"{path} is not a PLY file (no 'ply' magic); check the path")
    fmt = None
    elements: list[dict] = []
    while True:
        line = fh.readline()
        if not line:
            raise InputError(f"{path}: PLY header has no end_header; the file is truncated or corrupt")
        words = line.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            if len(words) < 3 or not words[2].isdigit():
                raise InputError(f"{path}: malformed PLY header line {line.decode('ascii', 'replace').strip()!r}")
            elements.append({"name": words[1], "count": int(words[2]), "props": []})
        elif words[0] == "property":
            if not elements:
                raise InputError(f"{path}: PLY property before any element")
            is_list = words[1:2] == ["list"]
            types = words[2:4] if is_list else words[1:2]
            if len(words) < (5 if is_list else 3) or any(t not in _PLY_TYPES for t in types):
                raise InputError(f"{path}: unsupported PLY property {line.decode('ascii', 'replace').strip()!r}; "
                                 f"types are {', '.join(sorted(_PLY_TYPES))}")
            if is_list:
                elements[-1]["props"].append((words[4], "list", _PLY_TYPES[words[2]], _PLY_TYPES[words[3]]))
            else:
                elements[-1]["props"].append((words[2], "scalar", _PLY_TYPES[words[1]], None))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements


def _read_binary_element(fh, el: dict, endian: str, path: Path) -> dict[str, np.ndarray]:
    props = el["props"]
    n = el["count"]
    if all(kind == "scalar" for _, kind, _, _ in props):
        dt = np.dtype([(name, endian + t) for name, _, t, _ in props])
        buf = fh.read(dt.itemsize * n)
        if len(buf) < dt.itemsize * n:
            raise InputError(f"{path}: PLY element '{el['name']}' is truncated; the file is incomplete")
        arr = np.frombuffer(buf, dtype=dt, count=n)
        return {name: arr[name].copy() for name, _, _, _ in props}
    # one list property (faces), possibly with scalars: try the all-triangles fast path first
    if len(props) == 1 and props[0][1] == "list":
        name, _, ct, it = props[0]
        dt = np.dtype([("n", endian + ct), ("v", endian + it, (3,))])
        pos = fh.tell()
        buf = fh.read(dt.itemsize * n)
        if len(buf) == dt.itemsize * n:
            arr = np.frombuffer(buf, dtype=dt, count=n)
            if np.all(arr["n"] == 3):
                return {name: arr["v"].astype(np.int64)}
        fh.seek(pos)
    out: dict[str, list] = {name: [] for name, _, _, _ in props}
    for _ in range(n):
        for name, kind, t, it in props:
            if kind == "scalar":
                size = np.dtype(t).itemsize
                out[name].append(np.frombuffer(fh.read(size), endian + t)[0])
            else:
                size = np.dtype(t).itemsize
                raw = fh.read(size)
                if len(raw) < size:
                    raise InputError(f"{path}: PLY element '{el['name']}' is truncated")
                k = int(np.frombuffer(raw, endian + t)[0])
                isz = np.dtype(it).itemsize
                out[name].append(np.frombuffer(fh.read(isz * k), endian + it).astype(np.int64))
    return {name: (out[name] if kind == "list" else np.array(out[name])) for name, kind, _, _ in props}


def _read_ascii_element(fh, el: dict, path: Path) -> dict[str, np.ndarray]:
    props = el["props"]
    out: dict[str, list] = {name: [] for name, _, _, _ in props}
    for _ in range(el["count"]):
        line = fh.readline()
        if not line:
            raise InputError(f"{path}: PLY element '{el['name']}' is truncated")
        words = line.split()
        i = 0
        for name, kind, _t, _ in props:
            if kind == "scalar":
                out[name].append(float(words[i]))
                i += 1
            else:
                k = int(words[i])
                out[name].append(np.array([int(w) for w in words[i + 1:i + 1 + k]], np.int64))
                i += 1 + k
    res = {}
    for name, kind, t, _ in props:
        res[name] = np.array(out[name], dtype=t) if kind == "scalar" else out[name]
    return res


def _triangulate(polys) -> np.ndarray:
    if isinstance(polys, np.ndarray):
        return polys.reshape(-1, 3).astype(np.int64)
    tris = []
    for p in polys:
        for j in range(1, len(p) - 1):
            tris.append((p[0], p[j], p[j + 1]))
    return np.array(tris, np.int64).reshape(-1, 3)


def read_ply(path: str | os.PathLike, data: bytes | None = None) -> PlyData:
    """Read a PLY point cloud or triangle mesh with all its vertex properties.

    Args:
        path: the file; with ``data`` it only names the file in messages.
        data: the file's bytes when already read (e.g. a decompressed ``.ply.gz``).

    Raises:
        InputError: missing, non-PLY, truncated or vertex-less file (the message names it).
    """
    path = Path(path)
    if data is None and not path.is_file():
        raise InputError(f"{path} not found; check the path")
    with (io.BytesIO(data) if data is not None else open(path, "rb")) as fh:
        fmt, elements = _parse_header(fh, path)
        data: dict[str, dict] = {}
        for el in elements:
            if fmt == "ascii":
                data[el["name"]] = _read_ascii_element(fh, el, path)
            else:
                endian = "<" if fmt == "binary_little_endian" else ">"
                data[el["name"]] = _read_binary_element(fh, el, endian, path)
    vert = data.get("vertex")
    if vert is None or not all(k in vert for k in ("x", "y", "z")):
        raise InputError(f"{path}: PLY has no vertex element with x, y, z")
    vertices = np.stack([vert.pop("x"), vert.pop("y"), vert.pop("z")], axis=1).astype(np.float64)
    normals = None
    if all(k in vert for k in ("nx", "ny", "nz")):
        normals = np.stack([vert.pop("nx"), vert.pop("ny"), vert.pop("nz")], axis=1).astype(np.float64)
    colors = None
    for names in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(k in vert for k in names):
            c = np.stack([vert.pop(k) for k in names], axis=1)
            if np.issubdtype(c.dtype, np.floating):
                c = np.clip(np.round(c * 255.0 if c.max(initial=0) <= 1.0 else c), 0, 255)
            colors = c.astype(np.uint8)
            break
    for k in ("alpha", "diffuse_alpha", "a"):
        vert.pop(k, None)
    faces = None
    face = data.get("face")
    if face is not None:
        key = "vertex_indices" if "vertex_indices" in face else "vertex_index" if "vertex_index" in face else None
        if key is not None:
            faces = _triangulate(face[key])
            if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
                raise InputError(f"{path}: PLY face indices out of range; the mesh is corrupt")
    scalars = {k: np.asarray(v, dtype=np.float64) for k, v in vert.items() if np.ndim(v) == 1}
    return PlyData(vertices=vertices, faces=faces, normals=normals, colors=colors, scalars=scalars)


def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    *,
    faces: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    scalars: dict[str, np.ndarray] | None = None,
    comments: list[str] | None = None,
    position_type: str = "f4",
    face_index_type: str = "i4",
) -> Path:
    """Write a binary little-endian PLY atomically.

    Args:
        vertices: ``(N, 3)`` positions, stored as ``position_type`` (float32: sub-micrometre at CT scale).
        faces: ``(F, 3)`` triangle indices or None for a point cloud.
        normals: ``(N, 3)`` stored as ``nx ny nz`` in ``position_type``.
        colors: ``(N, 3)`` uint8 stored as ``red green blue``.
        scalars: extra per-vertex properties (``{"distance_mm": d}``) stored as float32.
        comments: header comment lines (e.g. units and frame).
        position_type: ``"f4"`` (float) or ``"f8"`` (double) for positions and normals.
        face_index_type: ``"i4"`` (int) or ``"u4"`` (uint) for the face's vertex indices.
    """
    if position_type not in ("f4", "f8") or face_index_type not in ("i4", "u4"):
        raise ValueError(f"position_type {position_type!r} / face_index_type {face_index_type!r}: use f4|f8 / i4|u4")
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    n = len(vertices)
    fields = [("x", position_type), ("y", position_type), ("z", position_type)]
    cols = {"x": vertices[:, 0], "y": vertices[:, 1], "z": vertices[:, 2]}
    if normals is not None:
        normals = np.asarray(normals).reshape(n, 3)
        for i, k in enumerate(("nx", "ny", "nz")):
            fields.append((k, position_type))
            cols[k] = normals[:, i]
    if colors is not None:
        colors = np.asarray(colors).reshape(n, 3)
        for i, k in enumerate(("red", "green", "blue")):
            fields.append((k, "u1"))
            cols[k] = colors[:, i]
    for k, v in (scalars or {}).items():
        v = np.asarray(v).reshape(n)
        fields.append((k, "f4"))
        cols[k] = v
    dt = np.dtype([(k, "<" + t) for k, t in fields])
    arr = np.empty(n, dtype=dt)
    for k, _ in fields:
        arr[k] = cols[k]
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in (comments or [])]
    header.append(f"element vertex {n}")
    header += [f"property {_NP_TO_PLY[t]} {k}" for k, t in fields]
    face_arr = None
    if faces is not None:
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        header.append(f"element face {len(faces)}")
        header.append(f"property list uchar {_NP_TO_PLY[face_index_type]} vertex_indices")
        face_arr = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<" + face_index_type, (3,))])
        face_arr["n"] = 3
        face_arr["v"] = faces
    header.append("end_header")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(arr.tobytes())
            if face_arr is not None:
                fh.write(face_arr.tobytes())
    return Path(path)


# The layout the CT meshes (``ct/ct_mesh.ply``, the phantom's ``ct_mesh.ply``) have always had,
# from when Open3D wrote them: double positions and normals, uint indices and Open3D's header
# comment. Kept byte for byte so that those files, and the input hashes of runs made from them,
# do not change.
_F64_MESH_LAYOUT = {"position_type": "f8", "face_index_type": "u4", "comments": ["Created by Open3D"]}


def write_mesh_f64(
    path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None
) -> Path:
    """Write a triangle mesh (double precision, optional vertex normals) as binary PLY, atomically.

    Args:
        vertices: ``(N, 3)`` positions (the CT meshes: mm).
        faces: ``(F, 3)`` triangle indices.
        normals: ``(N, 3)`` unit vertex normals, or None to write none.
    """
    return write_ply(path, vertices, faces=faces, normals=normals, **_F64_MESH_LAYOUT)
