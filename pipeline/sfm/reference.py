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


def _pose_blocks(path: Path, frame_ids: list[int]) -> list[tuple[str, ...]]:
    """The 7 numbers (position x y z, orientation x y z w) of each pose of a ``motion.yaml``."""
    text = Path(path).read_text(encoding="utf-8")
    blocks = re.findall(
        r"position:\s*x:\s*" + _NUM + r"\s*y:\s*" + _NUM + r"\s*z:\s*" + _NUM
        + r"\s*orientation:\s*x:\s*" + _NUM + r"\s*y:\s*" + _NUM + r"\s*z:\s*" + _NUM + r"\s*w:\s*" + _NUM,
        text,
    )
    if len(blocks) != len(frame_ids):
        raise InputError(f"{path}: {len(blocks)} poses but {len(frame_ids)} frame numbers")
    return blocks


def load_motion_yaml(path: Path, frame_ids: list[int]) -> dict[int, np.ndarray]:
    """Camera centres (world frame) of a ROS-style ``motion.yaml``, keyed by frame number.

    The upstream README calls each pose "WORLD w.r.t. CAMERA" (``position`` + quaternion xyzw).
    Read as ``cam_from_world`` (centre ``-R^T t``) it fits our SfM of sinus-seq381-part1 worse
    (centre rms 3.0 % of the path, relative rotations over 5 frames off by 3.2 deg) than read as
    the camera's pose in the world (centre = ``position``: 1.4 %, 1.3 deg), the ROS convention of a
    ``frame_id`` world pose; so ``position`` is taken as the camera centre. ``frame_ids`` gives
    the frame number of each pose in file order (``visible_view_indexes`` beside it).
    """
    blocks = _pose_blocks(path, frame_ids)
    out = {}
    for fid, b in zip(frame_ids, blocks):
        out[int(fid)] = np.array([float(s) for s in b[:3]])
    return out


def load_motion_yaml_poses(path: Path, frame_ids: list[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``(R_world_from_cam, centre)`` of every pose of a ``motion.yaml`` (see :func:`load_motion_yaml`)."""
    blocks = _pose_blocks(path, frame_ids)
    return {int(f): (quat_xyzw_to_R(np.array([float(v) for v in b[3:]])), np.array([float(v) for v in b[:3]]))
            for f, b in zip(frame_ids, blocks)}


def _frame_number(name: str) -> int:
    return int(re.sub(r"\D", "", Path(name).stem) or -1)


def _points_only_ba(rec, pycolmap) -> None:
    """Re-optimise the 3-D points of ``rec`` with its poses and intrinsics fixed (Cauchy loss, 1 px)."""
    config = pycolmap.BundleAdjustmentConfig()
    for i in rec.reg_image_ids():
        config.add_image(i)
    for f in rec.reg_frame_ids():
        config.set_constant_rig_from_world_pose(f)
    for c in rec.cameras:
        config.set_constant_cam_intrinsics(c)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()


def _median_error_per_image(rec) -> dict[int, float]:
    out = {}
    for i in rec.reg_image_ids():
        im = rec.image(i)
        cam = rec.cameras[im.camera_id]
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in im.points2D if p.has_point3D()]
        if not obs:
            continue
        xy = np.array([o[0] for o in obs])
        proj = np.asarray(cam.img_from_cam(im.cam_from_world() * np.array([o[1] for o in obs])))
        err = np.linalg.norm(proj - xy, axis=1)
        out[_frame_number(im.name)] = float(np.median(np.where(np.isfinite(err), err, 1e3)))
    return out


def reference_pose_consistency(model_dir: Path, poses: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict:
    """How well the reference poses explain OUR image observations, beside our own poses.

    The reference (another SfM) is not ground truth. This puts its poses, similarity-fitted, in
    place of ours in our model, re-optimises only the 3-D points (intrinsics fixed) and measures
    the reprojection error of our observations; the same points-only optimisation on our poses
    gives the comparison. Frames where the reference's error is clearly larger are frames
    where its poses disagree with the image evidence (independently of which features: SIFT and
    flow observations both show it on sinus-seq381-part1).

    Returns ``ours_median_px``, ``reference_median_px`` (over all observations' per-image
    medians), ``per_frame`` {frame: (ours, reference) median px}.
    """
    import pycolmap

    from pipeline.geometry import umeyama

    rec = pycolmap.Reconstruction(str(model_dir))
    ids = {_frame_number(rec.image(i).name): i for i in rec.reg_image_ids()}
    keys = sorted(k for k in ids if k in poses)
    if len(keys) < 3:
        return {"n": len(keys)}
    C = np.array([rec.image(ids[k]).projection_center() for k in keys])
    T = umeyama(C, np.array([poses[k][1] for k in keys]))
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(T[:3, :3] / s), T[:3, 3]))
    ours = pycolmap.Reconstruction(rec)
    _points_only_ba(ours, pycolmap)
    for k in keys:
        R_world_from_cam, centre = poses[k]
        R = R_world_from_cam.T
        img = rec.image(ids[k])
        rec.frame(img.frame_id).set_cam_from_world(img.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ centre))
    _points_only_ba(rec, pycolmap)
    a, b = _median_error_per_image(ours), _median_error_per_image(rec)
    common = [k for k in keys if k in a and k in b]
    return {
        "n": len(common),
        "ours_median_px": float(np.median([a[k] for k in common])),
        "reference_median_px": float(np.median([b[k] for k in common])),
        "per_frame": {k: (round(a[k], 3), round(b[k], 3)) for k in common},
    }


def load_reference_folder(folder: Path) -> dict[int, np.ndarray]:
    """Centres of ``folder/motion.yaml`` with the frame numbers of ``visible_view_indexes``."""
    folder = Path(folder)
    ids = [int(s) for s in (folder / "visible_view_indexes").read_text(encoding="utf-8").split()]
    return load_motion_yaml(folder / "motion.yaml", ids)


def load_reference_poses(folder: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``(R_world_from_cam, centre)`` of ``folder/motion.yaml`` keyed by frame number."""
    folder = Path(folder)
    ids = [int(s) for s in (folder / "visible_view_indexes").read_text(encoding="utf-8").split()]
    return load_motion_yaml_poses(folder / "motion.yaml", ids)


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
