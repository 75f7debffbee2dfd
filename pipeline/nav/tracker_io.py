"""Reading tracker pose files and 4x4 rigid transforms (hand-eye, tracker-to-CT).

Tracker CSV (comma, semicolon, tab or space separated; ``#`` starts a comment line; a
``# units: mm|cm|m`` comment sets the position units)::

    # units: mm
    time_s,x,y,z,qw,qx,qy,qz
    12.040,10.2,-3.1,55.0,0.98,0.01,0.17,0.02
    ...

The first non-comment line is the header. Time: ``frame`` (source frame index, 0-based) or one of
``time_s``, ``time_ms``, ``time_us`` (tracker clock). Pose ``T_tracker_from_sensor``: either
``x y z qw qx qy qz`` (scalar-first unit quaternion; normalised on reading) or ``m00 .. m33``
(the 4x4 matrix row-major; the last row ``m30..m33`` may be left out).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
TIME_COLUMNS = {"time_s": 1.0, "time_ms": 1e-3, "time_us": 1e-6}
QUAT_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
MATRIX_COLUMNS = tuple(f"m{r}{c}" for r in range(4) for c in range(4))

#: the largest deviation of R^T R from I (and of det R from 1) accepted as a rotation
RIGID_TOL = 1e-3


@dataclass
class TrackerPoses:
    """Samples of a tracker file, sorted by time (or frame index)."""

    path: Path
    key_kind: str
    """'frame' or 'time'."""
    keys: np.ndarray
    """(N,) frame indices or times in seconds (tracker clock), strictly increasing."""
    T_tracker_from_sensor: np.ndarray
    """(N,4,4) rigid poses, translation in mm."""
    units: str
    """Units the file's positions were given in (converted to mm)."""


def _split(line: str) -> list[str]:
    return [t for t in re.split(r"[,;\t ]+", line.strip()) if t != ""]


def _parse_lines(path: Path, lines: list[str], units: str):
    """The header (lower case), the numeric rows with their 1-based line numbers, and the units
    (a ``# units: cm`` comment overrides ``units``)."""
    header: list[str] | None = None
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for no, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = re.match(r"#\s*units\s*[:=]\s*(\w+)", line, re.IGNORECASE)
            if m:
                units = m.group(1).lower()
            continue
        tokens = _split(line)
        if header is None:
            header = [t.lower() for t in tokens]
            continue
        if len(tokens) != len(header):
            raise InputError(f"tracker file {path} line {no}: {len(tokens)} values for {len(header)} columns "
                             f"({', '.join(header)}); fix or remove the line")
        try:
            rows.append([float(t) for t in tokens])
        except ValueError as exc:
            raise InputError(f"tracker file {path} line {no}: not a number ({exc}); fix or remove the line") from exc
        line_numbers.append(no)
    return header, rows, line_numbers, units


def _poses(path: Path, A: np.ndarray, col: dict[str, int], kind: str, scale: float, line_numbers: list[int]) -> np.ndarray:
    """``(N, 4, 4)`` rigid poses (translation in mm) from the quaternion or matrix columns of ``A``."""
    n = len(A)
    T = np.tile(np.eye(4), (n, 1, 1))
    if kind == "quaternion":
        q = A[:, [col["qx"], col["qy"], col["qz"], col["qw"]]]  # scipy is scalar-last
        norm = np.linalg.norm(q, axis=1)
        off = np.abs(norm - 1.0) > 0.01
        if off.any():
            i = int(np.argmax(off))
            raise InputError(f"tracker file {path} line {line_numbers[i]}: quaternion norm {norm[i]:.4f} is not 1 "
                             "(columns qw,qx,qy,qz must form a unit quaternion)")
        T[:, :3, :3] = Rotation.from_quat(q / norm[:, None]).as_matrix()
        T[:, :3, 3] = A[:, [col["x"], col["y"], col["z"]]] * scale
        return T
    for r in range(3):
        for c in range(4):
            T[:, r, c] = A[:, col[f"m{r}{c}"]]
    T[:, :3, 3] *= scale
    for i in range(n):
        problem = rigid_problem(T[i]) if all(f"m3{c}" not in col for c in range(4)) else rigid_problem(
            np.vstack([T[i, :3], A[i, [col[f"m3{c}"] for c in range(4)]]]))
        if problem:
            raise InputError(f"tracker file {path} line {line_numbers[i]}: the pose is not rigid ({problem}); "
                             "the m00..m22 block must be a rotation")
    return T


def read_tracker_csv(path: str | Path, units: str = "mm") -> TrackerPoses:
    """Read a tracker pose file (see the module docstring); :class:`InputError` naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"tracker file {path} not found; pass --tracker poses.csv")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise InputError(f"tracker file {path} is not a text CSV ({exc.reason}); export the poses as CSV") from exc
    header, rows, line_numbers, units = _parse_lines(path, lines, units)
    if units not in UNIT_TO_MM:
        raise InputError(f"tracker file {path}: units {units!r} unknown; use mm, cm or m (tracker.units or '# units: mm')")
    expected = "a header line such as 'time_s,x,y,z,qw,qx,qy,qz' or 'frame,m00,...,m33'"
    if header is None:
        raise InputError(f"tracker file {path} is empty; expected {expected} and one row per sample")
    col = {name: i for i, name in enumerate(header)}
    time_cols = [c for c in ("frame", *TIME_COLUMNS) if c in col]
    if len(time_cols) != 1:
        raise InputError(f"tracker file {path}: the header needs exactly one of frame, time_s, time_ms, time_us "
                         f"(found {', '.join(header)}); expected {expected}")
    if all(c in col for c in QUAT_COLUMNS):
        kind = "quaternion"
    elif all(c in col for c in MATRIX_COLUMNS[:12]):
        kind = "matrix"
    else:
        raise InputError(f"tracker file {path}: the header needs x,y,z,qw,qx,qy,qz or m00..m23 (found "
                         f"{', '.join(header)}); expected {expected}")
    if len(rows) < 2:
        raise InputError(f"tracker file {path} holds {len(rows)} sample(s); at least 2 are needed")
    A = np.asarray(rows, np.float64)
    bad = ~np.all(np.isfinite(A), axis=1)
    if bad.any():
        raise InputError(f"tracker file {path} line {line_numbers[int(np.argmax(bad))]}: NaN or infinite value; "
                         "drop the samples the tracker did not see")
    tcol = time_cols[0]
    keys = A[:, col[tcol]] * (1.0 if tcol == "frame" else TIME_COLUMNS[tcol])
    key_kind = "frame" if tcol == "frame" else "time"
    if key_kind == "frame" and not np.all(keys == np.round(keys)):
        raise InputError(f"tracker file {path}: the frame column must hold integer frame indices")
    T = _poses(path, A, col, kind, UNIT_TO_MM[units], line_numbers)
    order = np.argsort(keys, kind="stable")
    keys, T = keys[order], T[order]
    dup = np.diff(keys) <= 0
    if dup.any():
        raise InputError(f"tracker file {path}: two samples share the {tcol} {keys[int(np.argmax(dup))]:g}; "
                         "keep one sample per frame or time")
    return TrackerPoses(path, key_kind, keys, T, units)


def rigid_problem(T: np.ndarray) -> str:
    """'' when ``T`` is a rigid 4x4 transform, else what is wrong with it."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return f"expected a finite 4x4 matrix, got shape {T.shape}"
    if np.max(np.abs(T[3] - [0, 0, 0, 1])) > 1e-9:
        return f"last row is {T[3].tolist()}, not [0, 0, 0, 1]"
    R = T[:3, :3]
    orth = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if det < 0:
        return "determinant < 0 (a reflection)"
    if orth > RIGID_TOL or abs(det - 1.0) > RIGID_TOL:
        return f"rotation block deviates from orthonormal by {orth:.3g} (det {det:.6g}); scale or shear is not allowed"
    return ""


def read_rigid(path: str | Path, what: str, units: str = "mm") -> np.ndarray:
    """A 4x4 rigid transform from a text file (4 rows of 4 numbers, or 3 rows of 4; '#' comments).

    The rotation is re-orthonormalised (nearest rotation) after the rigidity check; the
    translation is converted from ``units`` to mm. :class:`InputError` names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file {path} not found")
    try:
        rows = [_split(r) for r in path.read_text(encoding="utf-8").splitlines()
                if r.strip() and not r.lstrip().startswith("#")]
        M = np.asarray([[float(v) for v in r] for r in rows], np.float64)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"{what} file {path}: cannot read a 4x4 matrix ({exc}); write 4 rows of 4 numbers") from exc
    if M.shape == (3, 4):
        M = np.vstack([M, [0, 0, 0, 1]])
    if M.shape == (1, 16):
        M = M.reshape(4, 4)
    if M.shape != (4, 4):
        raise InputError(f"{what} file {path}: expected 4 rows of 4 numbers, got shape {M.shape}")
    problem = rigid_problem(M)
    if problem:
        raise InputError(f"{what} file {path} is not a rigid transform: {problem}")
    U, _, Vt = np.linalg.svd(M[:3, :3])
    M[:3, :3] = U @ Vt
    if units not in UNIT_TO_MM:
        raise InputError(f"{what} file {path}: units {units!r} unknown; use mm, cm or m")
    M[:3, 3] *= UNIT_TO_MM[units]
    return M


def write_tracker_csv(path: str | Path, keys: np.ndarray, T_tracker_from_sensor: np.ndarray, *, key: str = "time_s",
                      units: str = "mm", comment: str = "") -> Path:
    """Write poses as a tracker CSV (position + scalar-first quaternion) that :func:`read_tracker_csv` reads."""
    from pipeline.io_utils import write_text

    T = np.asarray(T_tracker_from_sensor, np.float64).reshape(-1, 4, 4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x y z w
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)  # w >= 0: one of the two equal quaternions
    pos = T[:, :3, 3] / UNIT_TO_MM[units]
    lines = [f"# {line}" for line in comment.splitlines() if line.strip()]
    lines += [f"# units: {units}", f"{key},x,y,z,qw,qx,qy,qz"]
    fmt_key = (lambda v: f"{int(v)}") if key == "frame" else (lambda v: f"{v:.6f}")
    for k, p, qq in zip(keys, pos, q):
        lines.append(",".join([fmt_key(k), *(f"{v:.6f}" for v in p), *(f"{v:.9f}" for v in (qq[3], qq[0], qq[1], qq[2]))]))
    return write_text(path, "\n".join(lines) + "\n")
