"""Renderer ground truth: depth = ray-mesh distance, poses project surface points onto their pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.phantom.render import Renderer, camera_path, fov_mask, make_intrinsics
from pipeline.phantom.texture import MucosaTexture

from .conftest import ray_hits, small_config


def _setup(airway, **endoscope):
    cfg = small_config(**endoscope)
    intr = make_intrinsics(cfg.endoscope)
    poses = camera_path(airway, cfg.path, cfg.endoscope.frames, cfg.seed)
    r = Renderer(airway, intr, cfg.endoscope, MucosaTexture(cfg.texture, cfg.seed), cfg.seed)
    return cfg, intr, poses, r


def _pixel_rays_oracle(intr, u, v):
    """Unit camera rays of pixel centres (OpenCV integer convention), computed independently."""
    pts = np.stack([u, v], 1).astype(np.float64)
    if intr.model == "OPENCV_FISHEYE":
        # invert theta_d = theta (1 + k1 theta^2 + ...) by Newton's method
        k = np.asarray(intr.dist)
        xd = (pts - [intr.cx, intr.cy]) / [intr.fx, intr.fy]
        td = np.linalg.norm(xd, axis=1)
        th = td.copy()
        for _ in range(30):
            f = th * (1 + k[0] * th**2 + k[1] * th**4 + k[2] * th**6 + k[3] * th**8) - td
            df = 1 + 3 * k[0] * th**2 + 5 * k[1] * th**4 + 7 * k[2] * th**6 + 9 * k[3] * th**8
            th -= f / df
        dirxy = xd / np.maximum(td, 1e-12)[:, None] * np.sin(th)[:, None]
        d = np.concatenate([dirxy, np.cos(th)[:, None]], 1)
    else:
        d = np.concatenate([(pts - [intr.cx, intr.cy]) / [intr.fx, intr.fy], np.ones((len(pts), 1))], 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("model", ["PINHOLE", "OPENCV_FISHEYE"])
def test_depth_equals_ray_mesh_distance(small_airway, model):
    cfg, intr, poses, r = _setup(small_airway, model=model, fov_deg=120.0 if model != "PINHOLE" else 100.0)
    rng = np.random.default_rng(0)
    for T in poses[[0, -1]]:
        fr = r.render(T)
        v, u = np.nonzero(fov_mask(cfg.endoscope))
        pick = rng.choice(len(u), 300, replace=False)
        u, v = u[pick], v[pick]
        d_cam = _pixel_rays_oracle(intr, u, v)
        o = np.repeat(T[None, :3, 3], len(u), 0)
        t, fid = ray_hits(small_airway.vertices_mm, small_airway.faces, o, d_cam @ T[:3, :3].T)
        hit = np.isfinite(t)
        assert np.array_equal(fr.valid[v, u], hit)
        assert hit.mean() > 0.95
        z_true = t[hit] * d_cam[hit, 2]
        np.testing.assert_allclose(fr.depth_mm[v[hit], u[hit]], z_true, atol=2e-3, rtol=1e-5)
        assert np.all(fr.depth_mm[~fr.valid] == 0)


@pytest.mark.parametrize("model", ["PINHOLE", "OPENCV_FISHEYE"])
def test_surface_points_project_onto_the_pixels_with_their_depth(small_airway, model):
    """Mesh vertices visible from the camera, projected with the true pose (cv2), land where the
    rendered depth map has their camera z."""
    cfg, intr, poses, r = _setup(small_airway, model=model, fov_deg=120.0 if model != "PINHOLE" else 100.0)
    T = poses[2]
    fr = r.render(T)
    cam_from_ct = np.linalg.inv(T)
    p = small_airway.vertices_mm @ cam_from_ct[:3, :3].T + cam_from_ct[:3, 3]
    front = p[:, 2] > 1.0
    p = p[front][::7]  # a few hundred visible vertices are plenty
    rvec = np.zeros(3)
    if model == "OPENCV_FISHEYE":
        uv, _ = cv2.fisheye.projectPoints(p[:, None], rvec, rvec, intr.K, np.asarray(intr.dist))
    else:
        uv, _ = cv2.projectPoints(p[:, None], rvec, rvec, intr.K, None)
    uv = uv.reshape(-1, 2)
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (ui >= 1) & (vi >= 1) & (ui < cfg.endoscope.width - 1) & (vi < cfg.endoscope.height - 1)
    ui, vi, p, uv = ui[inside], vi[inside], p[inside], uv[inside]
    ok = fr.valid[vi, ui]
    ui, vi, p, uv = ui[ok], vi[ok], p[ok], uv[ok]
    # visibility oracle: an independent ray from the camera centre hits the vertex itself first
    dirs = p / np.linalg.norm(p, axis=1, keepdims=True)
    t, _ = ray_hits(small_airway.vertices_mm, small_airway.faces, np.repeat(T[None, :3, 3], len(p), 0),
                    dirs @ T[:3, :3].T)
    visible = np.abs(t - np.linalg.norm(p, axis=1)) < 1e-3
    assert visible.sum() > 150
    z = p[visible, 2]
    # bilinear depth at the projected location (the four neighbours all valid)
    x, y = uv[visible, 0], uv[visible, 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    ax, ay = x - x0, y - y0
    D, V = fr.depth_mm, fr.valid
    quad = V[y0, x0] & V[y0, x0 + 1] & V[y0 + 1, x0] & V[y0 + 1, x0 + 1]
    dz = (D[y0, x0] * (1 - ax) * (1 - ay) + D[y0, x0 + 1] * ax * (1 - ay) + D[y0 + 1, x0] * (1 - ax) * ay
          + D[y0 + 1, x0 + 1] * ax * ay)
    rel = np.abs(dz[quad] - z[quad]) / z[quad]
    assert np.median(rel) < 2e-3 and np.percentile(rel, 90) < 1e-2, (np.median(rel), np.percentile(rel, 90))


def test_camera_path_inside_forward_and_smooth(small_airway):
    cfg, intr, poses, r = _setup(small_airway)
    cfg.endoscope.frames = 40
    poses = camera_path(small_airway, cfg.path, 40, cfg.seed)
    c = poses[:, :3, 3]
    # rotations are proper
    R = poses[:, :3, :3]
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    # inside the lumen with clearance: independent rays in 12 directions across the camera's
    # optical axis all hit the wall (from inside: faces seen from the camera face it) > 1 mm away
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    local = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    dirs = np.concatenate([local @ Ri.T for Ri in R])
    org = np.repeat(c, len(ang), 0)
    t, fid = ray_hits(small_airway.vertices_mm, small_airway.faces, org, dirs)
    assert np.isfinite(t).all() and t.min() > 1.0
    facing = np.einsum("ij,ij->i", small_airway.face_normals[fid], dirs)
    assert (facing < 0).all()
    # smooth, monotone progress with overlap between neighbours
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert step.max() < 2.0 * np.median(step) and step.max() < 1.0
    # looking roughly forward: optical axis within 35 degrees of the direction of travel
    travel = np.gradient(c, axis=0)
    travel /= np.linalg.norm(travel, axis=1, keepdims=True)
    cosang = np.einsum("ij,ij->i", R[:, :, 2], travel)
    assert cosang.min() > np.cos(np.radians(35))


def test_images_black_outside_the_field_of_view_and_deterministic(small_airway):
    cfg, intr, poses, r = _setup(small_airway)
    a = r.render(poses[1])
    mask = fov_mask(cfg.endoscope)
    assert (a.image[~mask] == 0).all()
    assert not (a.valid & ~mask).any()
    inside = a.image[mask]
    assert 40 < inside.mean() < 200 and (inside == 255).mean() < 0.02
    b = Renderer(small_airway, intr, cfg.endoscope, MucosaTexture(cfg.texture, cfg.seed), cfg.seed).render(poses[1])
    assert np.array_equal(a.image, b.image)
    c = Renderer(small_airway, intr, cfg.endoscope, MucosaTexture(cfg.texture, cfg.seed + 1), cfg.seed + 1).render(poses[1])
    assert not np.array_equal(a.image, c.image)
    assert np.array_equal(a.depth_mm, c.depth_mm)  # geometry unchanged, only texture and noise


def test_texture_is_a_function_of_the_surface_point():
    from pipeline.phantom.config import TextureConfig

    tex = MucosaTexture(TextureConfig(), seed=0)
    rng = np.random.default_rng(1)
    p = rng.uniform(-50, 50, (1000, 3))
    a = tex.albedo(p)
    assert np.array_equal(a, tex.albedo(p[::-1])[::-1])  # independent of order and of other points
    assert a.min() >= 0 and a.max() <= 1 and a.std(0).min() > 0.02
    # multi-scale: nearby points (0.2 mm) still differ, points 20 um apart are almost equal
    d = rng.normal(size=p.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    near = np.abs(tex.albedo(p + 0.02 * d) - a).mean()
    mid = np.abs(tex.albedo(p + 0.2 * d) - a).mean()
    assert near < 0.3 * mid and mid > 0.01


def test_camera_path_from_a_file(small_airway, tmp_path):
    from scipy.spatial import cKDTree

    from pipeline.errors import InputError

    cfg = small_config()
    pts = small_airway.centerline_mm + np.array([1.0, -0.5, 0.0])  # off the centreline, still inside
    np.save(tmp_path / "path.npy", pts)
    np.savetxt(tmp_path / "path.txt", pts)
    cfg.path.path_file = str(tmp_path / "path.npy")
    cfg.path.lateral_offset = 0.0
    cfg.path.jitter_mm = 0.0
    poses = camera_path(small_airway, cfg.path, 8, seed=0)
    d, _ = cKDTree(pts).query(poses[:, :3, 3])
    assert d.max() < 0.3  # on the given path (up to its 1 mm smoothing)
    cfg.path.path_file = str(tmp_path / "path.txt")
    assert np.allclose(camera_path(small_airway, cfg.path, 8, seed=0), poses)
    (tmp_path / "bad.txt").write_text("1 2\n3 4\n")
    cfg.path.path_file = str(tmp_path / "bad.txt")
    with pytest.raises(InputError, match="M,3"):
        camera_path(small_airway, cfg.path, 8, seed=0)
