"""Meshes for tests and benchmarks of the closest-point engine.

``bent_tube``: a synthetic airway-like tube (millimetres); ``read_stl``: (gzipped) ASCII or
binary STL with duplicate vertices merged; ``load_upper_airway_mm``: the real CT airway of
``shared/data/upper-airway-pd01`` (centimetres upstream, converted to mm here). The bunny
loader lives in ``tests/fixtures/meshes.py``.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np

__all__ = ["bent_tube", "read_stl", "load_upper_airway_mm", "AIRWAY_TUBE_PARTS"]

#: The patches of the upper-airway data set that form one continuous tube.
AIRWAY_TUBE_PARTS = ("pharynx", "larynx", "trachea")


def bent_tube(
    n_triangles: int = 200_000,
    *,
    radius_mm: float = 9.0,
    length_mm: float = 150.0,
    bend_deg: float = 60.0,
    wobble: float = 0.15,
) -> tuple[np.ndarray, np.ndarray]:
    """An open tube along a circular arc whose radius varies along it (airway-like).

    Args:
        n_triangles: approximate number of triangles (rings x segments x 2).
        radius_mm: mean radius.
        length_mm: centre-line length.
        bend_deg: total bend of the centre line.
        wobble: relative radius variation (three bulges along the tube).

    Returns:
        vertices (V, 3) float64 in mm, faces (F, 3) int64.
    """
    # aspect: segment length along the tube ~ segment length around it
    circ = 2 * np.pi * radius_mm
    n_around = max(3, int(round(np.sqrt(n_triangles / 2 * circ / length_mm))))
    n_along = max(2, int(round(n_triangles / (2 * n_around))) + 1)
    t = np.linspace(0.0, 1.0, n_along)
    ang = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    bend = np.deg2rad(bend_deg)
    th = t * bend
    if bend > 0:
        arc_r = length_mm / bend
        centre = np.stack([arc_r * (1 - np.cos(th)), np.zeros_like(th), arc_r * np.sin(th)], 1)
    else:
        centre = np.stack([np.zeros_like(t), np.zeros_like(t), t * length_mm], 1)
    n1 = np.stack([np.cos(th), np.zeros_like(th), -np.sin(th)], 1)
    n2 = np.tile([0.0, 1.0, 0.0], (n_along, 1))
    r = radius_mm * (1 + wobble * np.sin(3 * 2 * np.pi * t))[:, None, None]
    v = centre[:, None, :] + r * (
        np.cos(ang)[None, :, None] * n1[:, None, :] + np.sin(ang)[None, :, None] * n2[:, None, :]
    )
    v = v.reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_along - 1), np.arange(n_around), indexing="ij")
    a = i * n_around + j
    b = i * n_around + (j + 1) % n_around
    c, d = a + n_around, b + n_around
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, f.astype(np.int64)


def read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an ASCII or binary STL (optionally gzipped); merge identical vertices."""
    path = Path(path)
    raw = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
    head = raw[:512].lstrip().lower()
    if head.startswith(b"solid") and b"facet" in raw[:2048]:
        rows = [ln.split()[1:4] for ln in raw.decode("ascii", "replace").splitlines() if ln.lstrip().startswith("vertex")]
        tri = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 3)
    else:
        n = int(np.frombuffer(raw, dtype="<u4", count=1, offset=80)[0])
        rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        tri = np.frombuffer(raw, dtype=rec, count=n, offset=84)["v"].astype(np.float64)
    verts, inverse = np.unique(tri.reshape(-1, 3), axis=0, return_inverse=True)
    return verts, inverse.reshape(-1, 3).astype(np.int64)


def load_upper_airway_mm(data_dir: Path, parts=AIRWAY_TUBE_PARTS) -> tuple[np.ndarray, np.ndarray]:
    """The CT airway patches ``parts`` of ``<data_dir>/upper-airway-pd01``, merged, in mm.

    Upstream the coordinates are centimetres (SOURCE.txt); they are multiplied by 10.
    """
    folder = Path(data_dir) / "upper-airway-pd01"
    vs, fs, off = [], [], 0
    for name in parts:
        v, f = read_stl(folder / f"{name}.stl.gz")
        vs.append(v * 10.0)
        fs.append(f + off)
        off += v.shape[0]
    return np.concatenate(vs), np.concatenate(fs)
