"""COLMAP's dense array files (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

The format is a text header ``width&height&channels&`` followed by little-endian float32 values,
slice by slice, each slice row-major (COLMAP ``mvs::Mat``). The dense stage also keeps its own
depth maps in this format (``dense/depth_maps/<name>.bin``) so that they stream through the run
folder instead of memory and so that COLMAP tools read them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.io_utils import atomic_path

_MAX_HEADER = 64


#: the files of a COLMAP model folder, binary or text (COLMAP 3.x: no rigs, no frames)
MODEL_FILES = (("cameras.bin", "images.bin", "points3D.bin"), ("cameras.txt", "images.txt", "points3D.txt"))


def is_model_dir(d: Path) -> bool:
    """Whether ``d`` is a COLMAP model folder (every file of :data:`MODEL_FILES`' binary or text set)."""
    d = Path(d)
    return d.is_dir() and any(all((d / f).is_file() for f in names) for names in MODEL_FILES)


def read_colmap_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP array file -> float32 (H, W) for one channel, else (H, W, C).

    Raises:
        InputError: not a COLMAP array file (header or size wrong).
    """
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(_MAX_HEADER)
        parts = head.split(b"&", 3)
        try:
            w, h, c = (int(p) for p in parts[:3])
        except (ValueError, IndexError):
            raise InputError(f"{path}: not a COLMAP depth/normal map (header 'width&height&channels&' expected)") from None
        if len(parts) < 4 or min(w, h, c) <= 0:
            raise InputError(f"{path}: not a COLMAP depth/normal map (header {head[:24]!r})")
        fh.seek(len(b"&".join(parts[:3])) + 1)
        data = np.fromfile(fh, dtype="<f4")
    if data.size != w * h * c:
        raise InputError(f"{path}: header says {w}x{h}x{c} values, the file holds {data.size}; the file is truncated")
    arr = data.reshape(c, h, w)
    return arr[0].copy() if c == 1 else np.ascontiguousarray(arr.transpose(1, 2, 0))


def write_colmap_array(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Write (H, W) or (H, W, C) float32 as a COLMAP array file (atomically)."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"expected (H, W) or (H, W, C), got shape {a.shape}")
    h, w, c = a.shape
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(f"{w}&{h}&{c}&".encode("ascii"))
            np.ascontiguousarray(a.transpose(2, 0, 1)).tofile(fh)
    return Path(path)
