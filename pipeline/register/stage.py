"""The ``register`` stage: a reconstructed cloud -> similarity ``T_ct_from_cloud`` on the CT mesh."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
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
    fragments: list[dict] = field(default_factory=list)
    """One entry per SfM fragment (empty without fragments): see :func:`register_fragments`."""
    merged_cloud: Path | None = None
    """``merged_cloud.ply``: the fragments that registered, together in CT mm (None without fragments)."""


@dataclass
class FragmentInput:
    """One further SfM fragment to register on its own (its own frame and scale)."""

    id: int
    cloud: Path | None
    """Its dense ``cloud.ply`` (SfM units of the fragment); None when the dense stage made none."""
    cameras: Path | None = None
    """Its ``cameras.json`` (camera centres in the fragment's frame)."""
    frames: int = 0
    """Keyframes registered in the fragment."""
    reason: str = ""
    """Why there is no cloud (the dense stage's message), when ``cloud`` is None."""
    prior: Path | None = None
    """The tracker's prior of this fragment (``tracker/fragments/<k>/prior.json``: ``T_ct_from_cloud``
    in the fragment's frame and its ``tolerance``); None: the automatic search."""


def load_cloud(path: Path) -> np.ndarray:
    """Points (N,3) of a PLY/PCD/XYZ/PTS point cloud (or the vertices of a mesh PLY), or a .npy."""
    return read_cloud(path)[0]


def read_cloud(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(points (N,3), per-point scalars of a PLY cloud, e.g. the dense stage's ``tri_angle_deg``;
    empty for other formats) of :func:`load_cloud`'s files, rows with NaN/inf coordinates dropped."""
    path = require_file(path, "cloud")
    scalars: dict[str, np.ndarray] = {}
    if path.suffix.lower() == ".npy":
        try:
            P = np.load(path)
        except ValueError as exc:
            raise InputError(f"{path} is not a valid .npy array ({exc})") from exc
    elif path.suffix.lower() == ".ply":  # our reader: Open3D reads a truncated PLY as garbage points
        from pipeline.io.ply import read_ply

        ply = read_ply(path)
        P, scalars = ply.vertices, dict(ply.scalars or {})
    else:
        from pipeline._o3d import o3d

        pcd = o3d.io.read_point_cloud(str(path))
        P = np.asarray(pcd.points)
        if len(P) == 0 and path.suffix.lower() in (".obj", ".stl", ".off"):
            P = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices)
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{path}: expected (N,3) points, got shape {P.shape}")
    finite = np.all(np.isfinite(P), axis=1)
    if finite.sum() < 10:
        raise InputError(f"{path} has {int(finite.sum())} finite points; at least 10 are needed (is the reconstruction empty?)")
    if not finite.all():
        log.warning("%s: dropping %d points with NaN/inf coordinates", path, int((~finite).sum()))
    scalars = {k: np.asarray(v)[finite] for k, v in scalars.items() if np.shape(v)[:1] == (len(P),)}
    return P[finite], scalars


def fit_selection(scalars: dict[str, np.ndarray], n_points: int, cfg: RegisterConfig) -> np.ndarray | None:
    """Mask of the points the fit uses, or None for all: those the dense stage triangulated
    under at least ``cfg.fit_min_tri_angle_deg`` (its ``tri_angle_deg`` scalar), when at least
    ``cfg.fit_min_fraction`` of the cloud is left. A cloud without the scalar is used whole."""
    angle = scalars.get("tri_angle_deg")
    if cfg.fit_min_tri_angle_deg <= 0 or angle is None or len(angle) != n_points:
        return None
    keep = np.asarray(angle, np.float64) >= cfg.fit_min_tri_angle_deg
    if keep.all() or keep.mean() < cfg.fit_min_fraction or keep.sum() < 10:
        return None
    return keep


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
    """Camera centres (K,3) in the cloud's frame: the sfm stage's ``cameras.json``, a COLMAP
    model folder (``sparse/0``: the registered images' projection centres) or a text file of
    N x 3 numbers (comma or space separated, '#' comments)."""
    path = Path(path)
    if path.is_dir():
        return _colmap_camera_centres(path)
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


def _colmap_camera_centres(folder: Path) -> np.ndarray:
    from pipeline.dense.workspace import find_workspace, read_model

    rec = read_model(find_workspace(folder))  # one-line errors that name the folder
    return np.array([rec.image(i).projection_center() for i in sorted(rec.reg_image_ids())], np.float64)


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
    fragments: list[FragmentInput] | None = None,
    main_frames: int = 0,
    keyframes: list[str] | None = None,
) -> RegisterResult:
    """Register ``cloud`` to ``ct_mesh`` (from the ``ct`` stage, mm); write the results.

    Writes ``out_dir/registration.json`` (``T_ct_from_cloud`` 4x4 row-major, scale, rms_mm,
    inlier_fraction, iterations, converged, reason, success, confidence, failure_reason,
    history, timings), ``out_dir/aligned_cloud.ply`` and the summary ``out_dir/register.json``
    (the same without the history). A failed registration is written
    too (``success: false`` with the reason); it does not raise.

    ``fragments``: further SfM fragments, each registered on its own (see
    :func:`register_fragments`); ``cloud`` is then fragment 0 (``main_frames`` keyframes) and
    ``registration.json`` also lists every fragment (``fragments``) and names ``merged_cloud.ply``.
    ``keyframes`` (every keyframe name in time order) enables the placement check of
    time-neighbouring fragments (:func:`placement_checks`).
    """
    t0 = time.perf_counter()
    P, scalars, V, F, C, T_init, init_kind = _load_inputs(cfg, cloud, ct_mesh, units, cameras, init, landmarks)
    from pipeline.register.tree import build_tree

    tree = build_tree(V, F)
    t_load = time.perf_counter() - t0
    target = None
    if fragments:
        from pipeline.register import matching as mt

        target = mt.Target.from_mesh(V, F, tree, seed=cfg.seed)  # prepared once for every fragment
    out_dir = Path(out_dir)
    reg, data, aligned_path, reg_path = _register_one(cfg, P, C, V, F, tree, target, T_init, out_dir,
                                                      fit=fit_selection(scalars, len(P), cfg))
    reg.timings["load"] = t_load
    data["timings"] = reg.timings
    data.update(cloud=str(cloud), ct_mesh=str(ct_mesh), init=init_kind, n_points=int(len(P)), n_faces=int(len(F)),
                cameras=str(cameras) if C is not None else None, n_cameras=0 if C is None else int(len(C)))
    frag_list: list[dict] = []
    merged = None
    if fragments:
        frag_list, merged = _add_fragments(cfg, data, reg, fragments, V, F, tree, target, out_dir, cloud=cloud,
                                           cameras=cameras, n_points=len(P), n_cameras=0 if C is None else len(C),
                                           main_frames=main_frames, init_kind=init_kind, keyframes=keyframes)
    reg_path = write_json(out_dir / "registration.json", data)
    write_json(out_dir / "register.json", {k: v for k, v in data.items() if k != "history"})
    if reg.success:
        log.info("registered: scale %.4g, RMS %.3g mm, inliers %.0f%%, confidence %.2f", reg.scale, reg.rms_mm, 100 * reg.inlier_fraction, reg.confidence)
    else:
        log.warning("registration FAILED: %s", reg.failure_reason)
    return RegisterResult(reg_path, aligned_path, reg.T_ct_from_cloud, reg.scale, reg.rms_mm, reg.inlier_fraction,
                          reg.success, reg.confidence, reg.failure_reason, frag_list, merged)


def _load_inputs(cfg: RegisterConfig, cloud: Path, ct_mesh: Path, units: str, cameras: Path | None,
                 init: Path | None, landmarks: Path | None):
    """(cloud points, their PLY scalars, CT vertices mm, faces, camera centres or None, initial
    transform or None, what the start is: 'automatic', 'transform FILE' or 'landmarks FILE'), with the ct stage's
    unit and sanity checks on the mesh (a mesh in metres is an error, not a failed fit)."""
    from pipeline.ct.mesh_io import load_ct_mesh
    from pipeline.ct.stage import check_units

    P, scalars = read_cloud(Path(cloud))
    V, F = load_ct_mesh(Path(ct_mesh), units)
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
    return P, scalars, V, F, C, T_init, init_kind


def _add_fragments(cfg: RegisterConfig, data: dict, reg: Registration, fragments: list[FragmentInput], V, F, tree,
                   target, out_dir: Path, *, cloud: Path, cameras: Path | None, n_points: int, n_cameras: int,
                   main_frames: int, init_kind: str, keyframes: list[str] | None):
    """Register the further fragments (the main cloud is fragment 0, already registered as
    ``reg``) and add them, their placement checks and the merged cloud to ``data``; returns
    (the fragments' summaries, the merged cloud's path or None)."""
    main = _fragment_summary(0, ".", reg, n_points, n_cameras, main_frames)
    main["init"] = init_kind
    frag_list, merged = register_fragments(cfg, fragments, V, F, tree, target, out_dir, main=(main, cloud, reg))
    data["fragments"] = frag_list
    if keyframes:
        paths = [(0, cameras, reg)] + [(f.id, f.cameras, None) for f in fragments]
        data["placement"] = placement_checks(frag_list, paths, keyframes)
    data["merged_cloud"] = str(merged) if merged is not None else None
    return frag_list, merged


def _register_one(cfg: RegisterConfig, P: np.ndarray, C: np.ndarray | None, V, F, tree, target, T_init,
                  out_dir: Path, *, fit: np.ndarray | None = None) -> tuple[Registration, dict, Path, Path]:
    """Register one cloud, fitted on the points of the mask ``fit`` (None: all; see
    :func:`fit_selection`); write ``out_dir/aligned_cloud.ply`` of every point (and nothing
    else); return the result."""
    P_fit = P if fit is None else P[fit]
    if fit is not None:
        log.info("register: fitting the %d of %d points triangulated under >= %g deg", len(P_fit), len(P),
                 cfg.fit_min_tri_angle_deg)
    reg: Registration = register_points(P_fit, tree, V, F, cfg, T_init=T_init, cameras=C, target=target)
    data = reg.to_json()
    data["n_fit_points"] = int(len(P_fit))
    aligned = sv.apply(reg.T_ct_from_cloud, P)
    from pipeline._o3d import o3d

    out_dir.mkdir(parents=True, exist_ok=True)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(aligned))
    aligned_path = out_dir / "aligned_cloud.ply"
    with atomic_path(aligned_path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd):
            raise OSError(f"could not write {aligned_path}")
    return reg, data, aligned_path, out_dir / "registration.json"


def _fragment_summary(fid: int, path: str, reg: Registration | None, n_points: int, n_cameras: int, frames: int,
                      reason: str = "") -> dict:
    if reg is None:
        return {"id": fid, "path": path, "frames": frames, "points": n_points, "cameras": n_cameras,
                "status": "no dense cloud", "success": False, "failure_reason": reason, "scale": None}
    return {"id": fid, "path": path, "frames": frames, "points": n_points, "cameras": n_cameras,
            "status": "registered" if reg.success else "failed", "success": bool(reg.success),
            "failure_reason": reg.failure_reason, "scale": float(reg.scale), "rms_mm": float(reg.rms_mm),
            "inlier_fraction": float(reg.inlier_fraction), "confidence": float(reg.confidence),
            "search": reg.search, "T_ct_from_cloud": np.asarray(reg.T_ct_from_cloud).tolist()}


def register_fragments(cfg: RegisterConfig, fragments: list[FragmentInput], V, F, tree, target, out_dir: Path, *,
                       main: tuple[dict, Path, Registration]) -> tuple[list[dict], Path | None]:
    """Register each further SfM fragment on its own (automatic search, its own scale) and merge
    those that succeeded, the main model's cloud included, in the CT frame.

    Each fragment's ``registration.json`` and ``aligned_cloud.ply`` go to ``out_dir/fragments/<k>/``.
    A fragment that failed (or has no dense cloud) is listed with its reason and left out of
    ``out_dir/merged_cloud.ply`` (points in CT mm, colours where the clouds had them, scalar
    ``fragment`` = the fragment's id). Returns (the fragment list, fragment 0 first; the merged
    cloud, None when no fragment registered).

    An initial transform and landmarks are in the main model's frame: they apply to fragment 0
    only. A fragment with its own tracker prior (``FragmentInput.prior``) starts from it within
    its tolerance, as fragment 0 does from ``tracker/prior.json``; each entry's ``init`` says
    which (``"tracker prior"`` or ``"automatic"``).
    """
    main_entry, main_cloud, main_reg = main
    entries = [main_entry]
    merge: list[tuple[int, Path, np.ndarray]] = [(0, Path(main_cloud), main_reg.T_ct_from_cloud)] if main_reg.success else []
    for f in fragments:
        fdir = Path(out_dir) / "fragments" / str(f.id)
        path = f"fragments/{f.id}"
        if f.cloud is None or not Path(f.cloud).is_file():
            why = f.reason or "the dense stage made no cloud for it"
            log.warning("register: fragment %d not registered: %s", f.id, why)
            entries.append(_fragment_summary(f.id, path, None, 0, 0, f.frames, why))
            continue
        try:
            P, scalars = read_cloud(Path(f.cloud))
            C = load_camera_centres(Path(f.cameras)) if f.cameras is not None and Path(f.cameras).is_file() else None
        except InputError as exc:
            log.warning("register: fragment %d not registered: %s", f.id, exc)
            entries.append(_fragment_summary(f.id, path, None, 0, 0, f.frames, str(exc)))
            continue
        fcfg, T_init, init_kind = _fragment_prior(cfg, f)
        log.info("register: fragment %d (%d frames, %d points, %s)", f.id, f.frames, len(P),
                 "from its tracker prior" if T_init is not None else "automatic search")
        reg, data, aligned, reg_path = _register_one(fcfg, P, C, V, F, tree, target, T_init, fdir,
                                                     fit=fit_selection(scalars, len(P), fcfg))
        data.update(cloud=str(f.cloud), fragment=f.id, n_points=int(len(P)), init=init_kind,
                    cameras=str(f.cameras) if C is not None else None, n_cameras=0 if C is None else int(len(C)))
        if T_init is not None:
            data["prior"] = str(f.prior)
        write_json(reg_path, data)
        entry = _fragment_summary(f.id, path, reg, len(P), 0 if C is None else len(C), f.frames)
        entry["init"] = init_kind
        entries.append(entry)
        if reg.success:
            log.info("register: fragment %d registered: scale %.4g, RMS %.3g mm", f.id, reg.scale, reg.rms_mm)
            merge.append((f.id, Path(f.cloud), reg.T_ct_from_cloud))
        else:
            log.warning("register: fragment %d FAILED: %s", f.id, reg.failure_reason)
    merged = _write_merged(Path(out_dir) / "merged_cloud.ply", merge) if merge else None
    ok = [e["id"] for e in entries if e["success"]]
    log.info("register: %d of %d fragments registered (%s)", len(ok), len(entries), ", ".join(map(str, ok)) or "none")
    return entries, merged


def _fragment_prior(cfg: RegisterConfig, f: FragmentInput) -> tuple[RegisterConfig, np.ndarray | None, str]:
    """(the config with the prior's tolerance, its ``T_ct_from_cloud``, ``"tracker prior"``) for a
    fragment with a tracker prior, else (``cfg``, None, ``"automatic"``): the tolerance replaces
    ``init_tolerance_*`` as the orchestrator does for fragment 0."""
    if f.prior is None or not Path(f.prior).is_file():
        return cfg, None, "automatic"
    import dataclasses

    from pipeline.io_utils import read_json

    tol = read_json(Path(f.prior))["tolerance"]
    fcfg = dataclasses.replace(cfg, init_tolerance_mm=float(tol["translation_mm"]),
                               init_tolerance_deg=float(tol["rotation_deg"]), init_tolerance_scale=float(tol["scale_ratio"]))
    return fcfg, load_transform(Path(f.prior)), "tracker prior"


def placement_checks(entries: list[dict], cameras: list[tuple[int, Path | None, object]], keyframes: list[str],
                     factor: float = 3.0, slack_mm: float = 2.0) -> list[dict]:
    """Do time-neighbouring registered fragments sit where the scope could have gone meanwhile?

    For each pair of registered fragments adjacent in time (``keyframes`` order), the gap between
    the last camera of the earlier and the first camera of the later one (CT mm) against the
    distance expected from the keyframes between them at the fragments' median camera step
    (mm per keyframe). ``consistent`` is false when the gap exceeds ``factor`` x expected +
    ``slack_mm``: one of the two is then placed wrongly (the check cannot say which); the
    verdicts are left as they are and the check is reported (and logged).

    ``cameras``: (fragment id, its ``cameras.json``, unused) for every fragment.
    """
    from pipeline.report.stage import load_cameras

    order = {n: i for i, n in enumerate(keyframes)}
    by_id = {e["id"]: e for e in entries}
    paths = []
    for fid, cam_path, _ in cameras:
        e = by_id.get(fid)
        if e is None or not e.get("success") or cam_path is None or not Path(cam_path).is_file():
            continue
        C, names = load_cameras(Path(cam_path))
        keep = [k for k, n in enumerate(names) if n in order]
        if len(keep) < 2:
            continue
        k_sorted = sorted(keep, key=lambda k: order[names[k]])
        idx = np.array([order[names[k]] for k in k_sorted])
        P = sv.apply(np.asarray(e["T_ct_from_cloud"], np.float64), C[k_sorted])
        steps = np.linalg.norm(np.diff(P, axis=0), axis=1) / np.diff(idx)
        paths.append((fid, idx, P, float(np.median(steps))))
    paths.sort(key=lambda p: p[1][0])
    checks = []
    for (ia, xa, pa, sa), (ib, xb, pb, sb) in zip(paths, paths[1:]):
        if xa[-1] >= xb[0]:
            continue  # interleaved in time: no single gap to judge
        expected = float((xb[0] - xa[-1]) * np.median([sa, sb]))
        gap = float(np.linalg.norm(pb[0] - pa[-1]))
        ok = gap <= factor * expected + slack_mm
        checks.append({"fragments": [ia, ib], "keyframes_between": int(xb[0] - xa[-1] - 1), "gap_mm": gap,
                       "expected_gap_mm": expected, "consistent": bool(ok)})
        if not ok:
            log.warning("register: fragments %d and %d are %.1f mm apart where %.1f mm were expected: one of them is "
                        "placed wrongly", ia, ib, gap, expected)
    return checks


def _write_merged(path: Path, parts: list[tuple[int, Path, np.ndarray]]) -> Path:
    """The clouds of ``parts`` (id, cloud, T_ct_from_cloud) mapped into CT mm, in one PLY."""
    from pipeline.report.ply import read_ply, write_ply

    xyz, rgb, nrm, ids = [], [], [], []
    for fid, cloud, T in parts:
        d = read_ply(cloud)
        xyz.append(sv.apply(T, d.vertices))
        n = len(d.vertices)
        rgb.append(d.colors if d.colors is not None else np.full((n, 3), 160, np.uint8))
        if d.normals is not None:
            nn = d.normals @ T[:3, :3].T
            nrm.append(nn / np.linalg.norm(nn, axis=1, keepdims=True).clip(1e-12))
        else:
            nrm.append(np.zeros((n, 3)))
        ids.append(np.full(n, float(fid)))
    return write_ply(path, np.concatenate(xyz), normals=np.concatenate(nrm), colors=np.concatenate(rgb).astype(np.uint8),
                     scalars={"fragment": np.concatenate(ids)},
                     comments=["units mm", "frame CT", "fragment id of the SfM fragment the point comes from"])
