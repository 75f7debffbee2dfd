"""A COLMAP workspace made from a phantom's truth, the way a user's GPU COLMAP would leave one.

The model (``sparse/0``, written by pycolmap's model writer) holds the true camera path and the
frames stage's undistorted PINHOLE camera; its 3-D points are true surface points with the
views that see them (depth test against the ray-cast depth); ``stereo/depth_maps`` holds depth
ray-cast from the true mesh along the true path, with relative noise and gross outliers as a
stereo matcher leaves them; ``images/`` the frames stage's keyframes. Everything is in CT mm, so
a cloud made from it is compared with the truth without any alignment.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np


def _raycast(scene, o3d, K: np.ndarray, T_world_from_cam: np.ndarray, h: int, w: int) -> np.ndarray:
    """(H, W) z-depth of the mesh at the COLMAP pixel centres (i + 0.5); 0 where nothing is hit."""
    v, u = np.mgrid[:h, :w].astype(np.float64) + 0.5
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    d_w = d_cam @ T_world_from_cam[:3, :3].T  # unnormalised: the hit parameter is the z-depth
    o = np.broadcast_to(T_world_from_cam[:3, 3], d_w.shape)
    rays = o3d.core.Tensor(np.hstack([o, d_w]).astype(np.float32))
    t = scene.cast_rays(rays)["t_hit"].numpy().reshape(h, w)
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)


def make_workspace(phantom_dir: Path, frames_dir: Path, out: Path, *, noise_rel: float = 0.002,
                   outlier_fraction: float = 0.03, seed: int = 0, depth_maps: bool = True) -> Path:
    """Write a COLMAP workspace (``sparse/0``, ``images/``, ``stereo/depth_maps``) into ``out``."""
    import pycolmap

    from pipeline._o3d import o3d
    from pipeline.camera import load_intrinsics
    from pipeline.dense.colmap_io import write_colmap_array
    from pipeline.phantom import load_ground_truth

    rng = np.random.default_rng(seed)
    gt = load_ground_truth(phantom_dir)
    pose_of = {Path(n).stem: T for n, T in zip(gt.names, gt.T_ct_from_camera, strict=True)}
    intr = load_intrinsics(frames_dir / "camera.yaml")
    w, h = intr.width, intr.height
    fx, fy, cx, cy = intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5  # OpenCV -> COLMAP pixel centres
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    mesh = o3d.io.read_triangle_mesh(str(gt.ct_mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    names = sorted(p.stem for p in (frames_dir / "images").glob("*.png") if p.stem in pose_of)
    depth, masks, cam_from_world = {}, {}, {}
    for n in names:
        depth[n] = _raycast(scene, o3d, K, pose_of[n], h, w)
        masks[n] = cv2.imread(str(frames_dir / "masks" / f"{n}.png"), cv2.IMREAD_GRAYSCALE) > 127
        cam_from_world[n] = np.linalg.inv(pose_of[n])

    # sparse points: a pixel grid of every other view, kept where >= 2 views see them (depth test)
    keypoints: dict[str, list] = {n: [] for n in names}
    tracks = []
    for n in names[::2]:
        vv, uu = np.mgrid[8:h - 8:12, 8:w - 8:12]
        vv, uu = vv.ravel(), uu.ravel()
        ok = masks[n][vv, uu] & (depth[n][vv, uu] > 0)
        z = depth[n][vv[ok], uu[ok]]
        xc = np.stack([(uu[ok] + 0.5 - cx) / fx * z, (vv[ok] + 0.5 - cy) / fy * z, z], 1)
        Xw = xc @ pose_of[n][:3, :3].T + pose_of[n][:3, 3]
        obs = [[] for _ in range(len(Xw))]
        for m in names:
            M = cam_from_world[m]
            Xm = Xw @ M[:3, :3].T + M[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = fx * Xm[:, 0] / Xm[:, 2] + cx
                v = fy * Xm[:, 1] / Xm[:, 2] + cy
            iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)
            inside = (Xm[:, 2] > 0) & (iu >= 0) & (iv >= 0) & (iu < w) & (iv < h)
            seen = np.zeros(len(Xw), bool)
            seen[inside] = masks[m][iv[inside], iu[inside]] & (
                np.abs(depth[m][iv[inside], iu[inside]] - Xm[inside, 2]) < 0.005 * Xm[inside, 2])
            for k in np.nonzero(seen)[0]:
                obs[k].append((m, len(keypoints[m])))
                keypoints[m].append((u[k], v[k]))
        tracks += [(Xw[k], obs[k]) for k in range(len(Xw)) if len(obs[k]) >= 2]

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[fx, fy, cx, cy],
                                                    camera_id=1))
    ids = {}
    for i, n in enumerate(names, start=1):
        kp = np.asarray(keypoints[n], np.float64).reshape(-1, 2)
        img = pycolmap.Image(name=f"{n}.png", keypoints=kp, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(cam_from_world[n][:3, :4]))
        ids[n] = i
    for X, obs in tracks:
        track = pycolmap.Track([pycolmap.TrackElement(ids[m], k) for m, k in obs])
        rec.add_point3D(X, track, np.array([200, 120, 100], np.uint8))
    (out / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out / "sparse" / "0"))
    (out / "images").mkdir(exist_ok=True)
    for n in names:
        shutil.copy(frames_dir / "images" / f"{n}.png", out / "images" / f"{n}.png")
    if depth_maps:
        dm_dir = out / "stereo" / "depth_maps"
        dm_dir.mkdir(parents=True, exist_ok=True)
        for n in names:
            d = depth[n] * (1 + noise_rel * rng.standard_normal(depth[n].shape)).astype(np.float32)
            bad = rng.random(d.shape) < outlier_fraction
            d[bad] *= rng.uniform(0.5, 1.5, int(bad.sum())).astype(np.float32)
            d[~masks[n]] = 0
            write_colmap_array(dm_dir / f"{n}.png.geometric.bin", d)
    return out


def split_model(workspace: Path, sfm_dir: Path, keeps) -> list:
    """Write ``workspace/sparse/0`` as SfM fragments: ``sfm_dir/fragments/<k>/model`` holds the
    images whose ids are in ``keeps[k]`` (the others deregistered), ``sfm_dir/model`` fragment 0.
    Returns the fragment models (``pycolmap.Reconstruction``)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(Path(workspace) / "sparse" / "0"))
    out = []
    for k, keep in enumerate(keeps):
        small = pycolmap.Reconstruction(rec)
        for i in list(small.reg_image_ids()):
            if i not in keep:
                small.deregister_frame(small.image(i).frame_id)
        (sfm_dir / "fragments" / str(k) / "model").mkdir(parents=True)
        small.write_binary(str(sfm_dir / "fragments" / str(k) / "model"))
        out.append(small)
    shutil.copytree(sfm_dir / "fragments" / "0" / "model", sfm_dir / "model")
    return out
