"""The ``register`` stage: a reconstructed cloud -> similarity ``T_ct_from_cloud`` on the CT mesh."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.io_utils import atomic_path, require_file, write_json
from pipeline.log import get_logger
from pipeline.register.api import Registration, landmark_transform, register_points
from pipeline.register.config import RegisterConfig
from pipeline.register import solvers as sv

log = get_logger(__name__)


@dataclass
class RegisterResult:
    """Outputs of the ``register`` stage."""

    registration: Path
    """``registration.json``."""
    aligned_cloud: Path
    """``aligned_cloud.ply``: the cloud mapped into CT mm."""
    T_ct_from_cloud: np.ndarray
    """4x4 similarity (scale included)."""
    scale: float
    rms_mm: float
    inlier_fraction: float
    success: bool
    confidence: float
    failure_reason: str


def load_cloud(path: Path) -> np.ndarray:
    """Points (N,3) of a PLY/PCD/XYZ/PTS point cloud (or the vertices of a mesh PLY), or a .npy."""
    path = require_file(path, "cloud")
    if path.suffix.lower() == ".npy":
        try:
            P = np.load(path)
        except ValueError as exc:
            raise InputError(f"{path} is not a valid .npy array ({exc})") from exc
    else:
        from pipeline._o3d import o3d

        pcd = o3d.io.read_point_cloud(str(path))
        P = np.asarray(pcd.points)
        if len(P) == 0 and path.suffix.lower() in (".ply", ".obj", ".stl", ".off"):
            P = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices)
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{path}: expected (N,3) points, got shape {P.shape}")
    finite = np.all(np.isfinite(P), axis=1)
    if finite.sum() < 10:
        raise InputError(f"{path} has {int(finite.sum())} finite points; at least 10 are needed (is the reconstruction empty?)")
    if not finite.all():
        log.warning("%s: dropping %d points with NaN/inf coordinates", path, int((~finite).sum()))
    return P[finite]


def load_transform(path: Path) -> np.ndarray:
    """4x4 ``T_ct_from_cloud`` from a JSON (key ``T_ct_from_cloud``, or a bare 4x4 list) or text file."""
    path = require_file(path, "initial transform")
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text(encoding="utf-8"))
            if isinstance(data, dict):
                data = data.get("T_ct_from_cloud", data.get("T"))
            T = np.asarray(data, dtype=np.float64)
        else:
            T = np.loadtxt(path, dtype=np.float64, delimiter=None)
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read a 4x4 matrix ({exc}); write 4 rows of 4 numbers or JSON {{\"T_ct_from_cloud\": [[...]]}}") from exc
    if T.shape == (16,):
        T = T.reshape(4, 4)
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1]])
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(f"{path}: expected a finite 4x4 matrix, got shape {T.shape}")
    try:
        sv.decompose_similarity(T)
    except ValueError as exc:
        raise InputError(f"{path}: the matrix is not a similarity (rotation x positive scale + translation)") from exc
    return T


def load_landmarks(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Paired landmarks: text rows ``x_cloud y_cloud z_cloud x_ct y_ct z_ct`` (comma or space
    separated, '#' comments), or JSON ``{"cloud": [[x,y,z],...], "ct": [[x,y,z],...]}``."""
    path = require_file(path, "landmarks")
    try:
        if path.suffix.lower() == ".json":
            d = json.loads(path.read_text(encoding="utf-8"))
            a, b = np.asarray(d["cloud"], float), np.asarray(d["ct"], float)
        else:
            text = path.read_text(encoding="utf-8").replace(",", " ")
            rows = [r.split() for r in text.splitlines() if r.strip() and not r.lstrip().startswith("#")]
            M = np.asarray(rows, dtype=np.float64)
            a, b = M[:, :3], M[:, 3:6]
    except (KeyError, ValueError, IndexError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read paired landmarks ({exc}); one row 'x y z X Y Z' (cloud, CT mm) per landmark") from exc
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 3:
        raise InputError(f"{path}: need >= 3 landmark pairs of 3 coordinates each, got {a.shape} and {b.shape}")
    return a, b


def load_camera_centres(path: Path) -> np.ndarray:
    """Camera centres (K,3) in the cloud's frame: the sfm stage's ``cameras.json`` or a text
    file of N x 3 numbers (comma or space separated, '#' comments)."""
    path = require_file(path, "camera centres")
    if path.suffix.lower() == ".json":
        from pipeline.report.stage import load_cameras

        C, _ = load_cameras(path)
    else:
        try:
            text = path.read_text(encoding="utf-8").replace(",", " ")
            rows = [r.split() for r in text.splitlines() if r.strip() and not r.lstrip().startswith("#")]
            C = np.asarray(rows, dtype=np.float64)
        except ValueError as exc:
            raise InputError(f"{path}: cannot read camera centres ({exc}); write one 'x y z' row per camera") from exc
    if C.ndim != 2 or C.shape[1] != 3 or len(C) == 0 or not np.isfinite(C).all():
        raise InputError(f"{path}: expected N x 3 finite camera centres (cloud frame), got shape {C.shape}")
    return C


def parse_tolerance(text: str) -> tuple[float, float, float]:
    """``'15mm,30deg,2x'`` -> (15.0, 30.0, 2.0); any order, units required."""
    mm = deg = fac = None
    for part in str(text).replace(" ", "").split(","):
        low = part.lower()
        try:
            if low.endswith("mm"):
                mm = float(low[:-2])
            elif low.endswith("deg"):
                deg = float(low[:-3])
            elif low.endswith("x"):
                fac = float(low[:-1])
            else:
                raise ValueError(part)
        except ValueError:
            raise InputError(f"--init-tolerance {text!r}: write e.g. '15mm,30deg,2x' (position, rotation, scale factor)") from None
    if mm is None or deg is None or fac is None or mm < 0 or deg < 0 or fac < 1:
        raise InputError(f"--init-tolerance {text!r}: give all three, e.g. '15mm,30deg,2x' (mm >= 0, deg >= 0, factor >= 1)")
    return mm, deg, fac


def run(
    cfg: RegisterConfig,
    *,
    cloud: Path,
    ct_mesh: Path,
    out_dir: Path,
    init: Path | None = None,
    landmarks: Path | None = None,
    cameras: Path | None = None,
    units: str = "mm",
) -> RegisterResult:
    """Register ``cloud`` to ``ct_mesh`` (from the ``ct`` stage, mm); write the results.

    Writes ``out_dir/registration.json`` (``T_ct_from_cloud`` 4x4 row-major, scale, rms_mm,
    inlier_fraction, iterations, converged, reason, success, confidence, failure_reason,
    history, timings), ``out_dir/aligned_cloud.ply`` and the summary ``out_dir/register.json``
    (the same without the history). A failed registration is written
    too (``success: false`` with the reason); it does not raise.
    """
    from pipeline.ct.mesh_io import load_ct_mesh
    from pipeline.register.tree import build_tree

    from pipeline.ct.stage import check_units

    t0 = time.perf_counter()
    P = load_cloud(Path(cloud))
    V, F = load_ct_mesh(Path(ct_mesh), units)
    # the ct stage's unit and sanity checks (a mesh in metres is an error, not a failed fit)
    for w in check_units(V.max(axis=0) - V.min(axis=0), units, str(ct_mesh)):
        log.warning("%s", w)
    C = None
    if cameras is not None:
        C = load_camera_centres(Path(cameras))
    T_init = None
    init_kind = "automatic"
    if init is not None:
        T_init = load_transform(Path(init))
        init_kind = f"transform {init}"
    elif landmarks is not None:
        a, b = load_landmarks(Path(landmarks))
        try:
            T_init = landmark_transform(a, b, with_scale=cfg.estimate_scale)
        except ValueError as exc:
            raise InputError(f"{landmarks}: {exc} (landmarks must not be collinear)") from exc
        init_kind = f"landmarks {landmarks}"
    tree = build_tree(V, F)
    t_load = time.perf_counter() - t0
    reg: Registration = register_points(P, tree, V, F, cfg, T_init=T_init, cameras=C)
    reg.timings["load"] = t_load
    out_dir = Path(out_dir)
    data = reg.to_json()
    data.update(cloud=str(cloud), ct_mesh=str(ct_mesh), init=init_kind, n_points=int(len(P)), n_faces=int(len(F)),
                cameras=str(cameras) if C is not None else None, n_cameras=0 if C is None else int(len(C)))
    aligned = sv.apply(reg.T_ct_from_cloud, P)
    from pipeline._o3d import o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(aligned))
    aligned_path = out_dir / "aligned_cloud.ply"
    with atomic_path(aligned_path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd):
            raise OSError(f"could not write {aligned_path}")
    reg_path = write_json(out_dir / "registration.json", data)
    write_json(out_dir / "register.json", {k: v for k, v in data.items() if k != "history"})
    if reg.success:
        log.info("registered: scale %.4g, RMS %.3g mm, inliers %.0f%%, confidence %.2f", reg.scale, reg.rms_mm, 100 * reg.inlier_fraction, reg.confidence)
    else:
        log.warning("registration FAILED: %s", reg.failure_reason)
    return RegisterResult(reg_path, aligned_path, reg.T_ct_from_cloud, reg.scale, reg.rms_mm, reg.inlier_fraction, reg.success, reg.confidence, reg.failure_reason)
