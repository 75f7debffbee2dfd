"""Compare SfM camera centres with a reference trajectory (e.g. another SfM's ``motion.yaml``).

The reference has an arbitrary scale and frame, so the SfM centres are mapped onto it by the
least-squares similarity (Umeyama) and the residual is expressed as a fraction of the reference
path length (sum of the distances between consecutive reference centres of the compared frames).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry import apply, umeyama

_NUM = r"(-?[0-9.eE+-]+)"


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion given as (x, y, z, w)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def load_motion_yaml(path: Path, frame_ids: list[int]) -> dict[int, np.ndarray]:
    """Camera centres (world frame) of a ROS-style ``motion.yaml``, keyed by frame number.

    The upstream README calls each pose "WORLD w.r.t. CAMERA" (``position`` + quaternion xyzw).
    Read as ``cam_from_world`` (centre ``-R^T t``) it fits our SfM of sinus-seq381-part1 worse
    (centre rms 3.0 % of the path, relative rotations over 5 frames off by 3.2 deg) than read as
    the camera's pose in the world (centre = ``position``: 1.4 %, 1.3 deg), the ROS convention of a
    ``frame_id`` world pose; so ``position`` is taken as the camera centre. ``frame_ids`` gives
    the frame number of each pose in file order (``visible_view_indexes`` beside it).
    """
    text = Path(path).read_text(encoding="utf-8")
    blocks = re.findall(
        r"position:\s*x:\s*" + _NUM + r"\s*y:\s*" + _NUM + r"\s*z:\s*" + _NUM
        + r"\s*orientation:\s*x:\s*" + _NUM + r"\s*y:\s*" + _NUM + r"\s*z:\s*" + _NUM + r"\s*w:\s*" + _NUM,
        text,
    )
    if len(blocks) != len(frame_ids):
        raise InputError(f"{path}: {len(blocks)} poses but {len(frame_ids)} frame numbers")
    out = {}
    for fid, b in zip(frame_ids, blocks):
        out[int(fid)] = np.array([float(s) for s in b[:3]])
    return out


def load_reference_folder(folder: Path) -> dict[int, np.ndarray]:
    """Centres of ``folder/motion.yaml`` with the frame numbers of ``visible_view_indexes``."""
    folder = Path(folder)
    ids = [int(s) for s in (folder / "visible_view_indexes").read_text(encoding="utf-8").split()]
    return load_motion_yaml(folder / "motion.yaml", ids)


def centre_error(centres: dict[str, np.ndarray], reference: dict[int, np.ndarray]) -> dict:
    """Similarity-fit SfM centres onto reference centres; errors as % of the reference path.

    Args:
        centres: SfM camera centres keyed by frame name (digits of the stem = frame number).
        reference: reference centres keyed by frame number.

    Returns:
        ``n`` (frames compared), ``path_length`` (reference units), ``rms_pct``, ``max_pct``,
        ``median_pct`` (errors as % of the path length), ``scale``.
    """
    keys = sorted(k for k in centres if int(re.sub(r"\D", "", k) or -1) in reference)
    if len(keys) < 3:
        return {"n": len(keys)}
    p = np.array([centres[k] for k in keys])
    q = np.array([reference[int(re.sub(r"\D", "", k))] for k in keys])
    T = umeyama(p, q)
    err = np.linalg.norm(apply(T, p) - q, axis=1)
    path = float(np.linalg.norm(np.diff(q, axis=0), axis=1).sum())
    return {
        "n": len(keys),
        "path_length": path,
        "rms_pct": float(100 * np.sqrt(np.mean(err**2)) / path),
        "median_pct": float(100 * np.median(err) / path),
        "max_pct": float(100 * err.max() / path),
        "scale": float(np.cbrt(np.linalg.det(T[:3, :3]))),
    }
