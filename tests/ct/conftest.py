"""Generators of the CT tests: simple meshes, synthetic CT volumes and independent file writers."""

from __future__ import annotations

import numpy as np


def open_cylinder(radius=8.0, height=60.0, sections=64, rings=30):
    """An open tube along z (no caps): vertices (V,3), faces (F,3), wound outward."""
    th = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    z = np.linspace(-height / 2, height / 2, rings)
    V = np.array([[radius * np.cos(t), radius * np.sin(t), zz] for zz in z for t in th])
    F = []
    for r in range(rings - 1):
        for k in range(sections):
            a, b = r * sections + k, r * sections + (k + 1) % sections
            c, d = a + sections, b + sections
            F += [(a, b, d), (a, d, c)]
    return V, np.array(F, dtype=np.int64)


def tube_volume(shape=(60, 48, 48), spacing=(1.0, 0.8, 0.8), radius_mm=8.0, body_radius_mm=16.0):
    """CT array (z, y, x) in HU: outside air, a cylindrical body of tissue (+40 HU) and an air
    lumen (-1000 HU) along z through the body (cut by the first and last slices), with a
    partial-volume ramp of one voxel at the walls. Returns (array, spacing_xyz)."""
    nz, ny, nx = shape
    sz, sy, sx = spacing
    z, y, x = np.meshgrid(np.arange(nz) * sz, (np.arange(ny) - (ny - 1) / 2) * sy, (np.arange(nx) - (nx - 1) / 2) * sx, indexing="ij")
    r = np.hypot(x, y)
    # tissue fraction: 1 inside the body wall, 0 in the lumen and outside, linear ramps
    lumen = np.clip((r - radius_mm) / sx + 0.5, 0, 1)
    body = np.clip((body_radius_mm - r) / sx + 0.5, 0, 1)
    frac = np.minimum(lumen, body)
    hu = -1000 + frac * 1040.0
    return hu.astype(np.float32), (sx, sy, sz)


def write_vtk_legacy_ascii(path, V, F):
    lines = ["# vtk DataFile Version 3.0", "test", "ASCII", "DATASET POLYDATA", f"POINTS {len(V)} float"]
    lines += [" ".join(f"{c:.9g}" for c in v) for v in V]
    lines += [f"POLYGONS {len(F)} {4 * len(F)}"] + [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def write_vtk_legacy_binary(path, V, F):
    head = f"# vtk DataFile Version 3.0\ntest\nBINARY\nDATASET POLYDATA\nPOINTS {len(V)} double\n".encode()
    pts = np.asarray(V, ">f8").tobytes()
    cells = np.hstack([np.full((len(F), 1), 3), F]).astype(">i4").tobytes()
    path.write_bytes(head + pts + f"\nPOLYGONS {len(F)} {4 * len(F)}\n".encode() + cells + b"\n")


def write_vtp(path, V, F, binary=False):
    import base64

    def arr(name, a, typ, ncomp=None):
        attrs = f'type="{typ}" Name="{name}"' + (f' NumberOfComponents="{ncomp}"' if ncomp else "")
        if binary:
            raw = np.ascontiguousarray(a).tobytes()
            data = base64.b64encode(np.uint32(len(raw)).tobytes() + raw).decode()
            return f'<DataArray {attrs} format="binary">{data}</DataArray>'
        return f'<DataArray {attrs} format="ascii">{" ".join(map(str, np.ravel(a)))}</DataArray>'

    xml = (
        '<?xml version="1.0"?><VTKFile type="PolyData" version="0.1" byte_order="LittleEndian">'
        f'<PolyData><Piece NumberOfPoints="{len(V)}" NumberOfPolys="{len(F)}">'
        f"<Points>{arr('Points', np.asarray(V, '<f4'), 'Float32', 3)}</Points>"
        f"<Polys>{arr('connectivity', np.asarray(F, '<i4').ravel(), 'Int32')}"
        f"{arr('offsets', (np.arange(len(F), dtype='<i4') + 1) * 3, 'Int32')}</Polys>"
        "</Piece></PolyData></VTKFile>"
    )
    path.write_text(xml)
