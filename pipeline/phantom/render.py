"""Endoscope camera, camera path and CPU ray-cast renderer (Open3D RaycastingScene).

Frames: ``T_ct_from_camera`` (4x4, mm) maps OpenCV camera coordinates (x right, y down,
z forward) to CT/mesh coordinates. Pixel (u, v) centres sit at integer coordinates (OpenCV),
so the optical centre ``(cx, cy)`` of a W x H image is ``((W - 1) / 2, (H - 1) / 2)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from pipeline.camera import Intrinsics
from pipeline.errors import ConfigError, InputError
from pipeline.phantom.anatomy import Airway, _Closest, _resample_polyline, _rotation_minimizing_frames
from pipeline.phantom.config import EndoscopeConfig, PathConfig
from pipeline.phantom.texture import MucosaTexture


# ----------------------------------------------------------------------------- camera


def make_intrinsics(cfg: EndoscopeConfig) -> Intrinsics:
    """Intrinsics whose circular field of view (``fov_deg`` across) fills ``fov_circle_fraction``."""
    w, h = int(cfg.width), int(cfg.height)
    if w < 16 or h < 16:
        raise ConfigError(f"image size {w}x{h} too small; use at least 16x16")
    if not 10.0 <= cfg.fov_deg <= 170.0:
        raise ConfigError(f"fov_deg {cfg.fov_deg} out of range 10..170")
    r_c = circle_radius_px(cfg)
    half = math.radians(cfg.fov_deg) / 2
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    model = cfg.model.upper()
    if model == "PINHOLE":
        if cfg.fov_deg >= 160:
            raise ConfigError("a pinhole camera cannot see 160 degrees or more; use --fisheye")
        f = r_c / math.tan(half)
        return Intrinsics("PINHOLE", w, h, f, f, cx, cy, ())
    if model == "OPENCV_FISHEYE":
        k = [float(x) for x in (list(cfg.fisheye_k) + [0.0] * 4)[:4]]
        th = half
        theta_d = th * (1 + k[0] * th**2 + k[1] * th**4 + k[2] * th**6 + k[3] * th**8)
        f = r_c / theta_d
        return Intrinsics("OPENCV_FISHEYE", w, h, f, f, cx, cy, tuple(k))
    raise ConfigError(f"camera model {cfg.model!r} unknown; use PINHOLE or OPENCV_FISHEYE")


def circle_radius_px(cfg: EndoscopeConfig) -> float:
    """Radius of the circular field of view in px: ``fov_circle_fraction`` x half the shorter image side."""
    return float(cfg.fov_circle_fraction) * min(cfg.width, cfg.height) / 2.0


def fov_mask(cfg: EndoscopeConfig) -> np.ndarray:
    """(H,W) bool: inside the circular field of view."""
    h, w = cfg.height, cfg.width
    v, u = np.mgrid[0:h, 0:w]
    return (u - (w - 1) / 2.0) ** 2 + (v - (h - 1) / 2.0) ** 2 <= circle_radius_px(cfg) ** 2


def pixel_rays(intr: Intrinsics, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (K,3) in the camera frame for the pixels of ``mask``, and their flat indices."""
    v, u = np.nonzero(mask)
    pts = np.stack([u, v], 1).astype(np.float64)
    if intr.model == "OPENCV_FISHEYE":
        und = cv2.fisheye.undistortPoints(pts[:, None, :], intr.K, np.asarray(intr.dist, np.float64)).reshape(-1, 2)
    else:
        und = (pts - [intr.cx, intr.cy]) / [intr.fx, intr.fy]
    d = np.concatenate([und, np.ones((len(und), 1))], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d, v * mask.shape[1] + u


def project_points(intr: Intrinsics, points_cam: np.ndarray) -> np.ndarray:
    """(N,2) pixel coordinates of camera-frame points (N,3) with z > 0."""
    p = np.asarray(points_cam, np.float64).reshape(-1, 1, 3)
    zero = np.zeros(3)
    if intr.model == "OPENCV_FISHEYE":
        uv, _ = cv2.fisheye.projectPoints(p, zero, zero, intr.K, np.asarray(intr.dist, np.float64))
    else:
        uv, _ = cv2.projectPoints(p, zero, zero, intr.K, np.zeros(5))
    return uv.reshape(-1, 2)


# ----------------------------------------------------------------------------- path


def read_path_file(path: str) -> np.ndarray:
    """Camera path points (M,3) mm from ``.npy`` or whitespace/comma text."""
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise InputError(f"camera path file {p} not found")
    try:
        pts = np.load(p) if p.suffix == ".npy" else np.loadtxt(p, delimiter="," if p.suffix == ".csv" else None)
    except Exception as exc:
        raise InputError(f"cannot read camera path {p}: {exc}; give (M,3) points in mm") from exc
    pts = np.asarray(pts, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.isfinite(pts).all():
        raise InputError(f"camera path {p} must hold (M,3) finite points in mm, M >= 2; got shape {pts.shape}")
    return pts


def _smooth_signal(rng: np.random.Generator, s: np.ndarray, wavelength: float, n: int = 3) -> np.ndarray:
    """Smooth random function of arc length in [-1, 1] (sum of sinusoids)."""
    out = np.zeros_like(s)
    for k in range(1, n + 1):
        out += rng.uniform(0.5, 1.0) / k * np.sin(2 * np.pi * k * s / wavelength + rng.uniform(0, 2 * np.pi))
    return out / sum(1.0 / k for k in range(1, n + 1))


def camera_path(airway: Airway, cfg: PathConfig, n_frames: int, seed: int) -> np.ndarray:
    """Poses ``T_ct_from_camera`` (N,4,4) along the path, looking roughly forward, inside the lumen."""
    if n_frames < 1:
        raise ConfigError("frames must be >= 1")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 99]))
    base = read_path_file(cfg.path_file) if cfg.path_file else airway.centerline_mm
    pts = _resample_polyline(base, 0.25)
    pts = gaussian_filter1d(pts, 4.0, axis=0, mode="nearest")  # 1 mm smoothing
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_all = np.concatenate([[0.0], np.cumsum(seg)])
    total = s_all[-1]
    length = cfg.length_mm if cfg.length_mm > 0 else total - cfg.end_margin_mm - cfg.start_mm
    s0, s1 = cfg.start_mm, cfg.start_mm + length
    if s0 < 0 or length < 0 or s1 > total + 1e-6:
        raise ConfigError(f"camera path {s0:.1f}..{s1:.1f} mm does not fit the {total:.1f} mm path; "
                          "lower phantom.path.start_mm / length_mm")
    s = np.linspace(s0, s1, n_frames) if n_frames > 1 else np.array([s0])
    t_all, n_all, b_all = _rotation_minimizing_frames(pts)

    def at(arr, q):
        return np.stack([np.interp(q, s_all, arr[:, k]) for k in range(3)], 1)

    p = at(pts, s)
    nn, bb = at(n_all, s), at(b_all, s)
    closest = _Closest(airway.vertices_mm, airway.faces)
    r_local = np.abs(closest.query(p)[2])
    ox = _smooth_signal(rng, s, cfg.offset_wavelength_mm)
    oy = _smooth_signal(rng, s, cfg.offset_wavelength_mm * 1.3)
    offset = cfg.lateral_offset * r_local[:, None] * (ox[:, None] * nn + oy[:, None] * bb)
    offset += rng.normal(0.0, cfg.jitter_mm, size=offset.shape)
    centres = p + offset
    # keep inside the lumen with clearance: shrink offsets where needed
    for _ in range(8):
        sd = closest.query(centres)[2]
        bad = sd < np.maximum(0.4 * r_local, cfg.min_clearance_mm)
        if not bad.any():
            break
        offset[bad] *= 0.5
        centres = p + offset
    ahead = np.minimum(s + cfg.look_ahead_mm, total)
    target = at(pts, ahead)
    t_end = t_all[-1]
    over = s + cfg.look_ahead_mm - total
    target[over > 0] += np.outer(over[over > 0], t_end)
    fwd = target - centres
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    wx = np.radians(cfg.view_wander_deg) * _smooth_signal(rng, s, 35.0)
    wy = np.radians(cfg.view_wander_deg) * _smooth_signal(rng, s, 45.0)
    roll = np.radians(cfg.roll_deg) * _smooth_signal(rng, s, 60.0)
    poses = np.zeros((n_frames, 4, 4))
    for i in range(n_frames):
        z = fwd[i]
        up = nn[i] - z * (nn[i] @ z)
        if np.linalg.norm(up) < 1e-6:
            up = bb[i] - z * (bb[i] @ z)
        y = up / np.linalg.norm(up)
        x = np.cross(y, z)
        R = np.stack([x, y, z], 1)  # columns: camera axes in CT
        R = R @ Rotation.from_rotvec([wy[i], wx[i], roll[i]]).as_matrix()
        jit = Rotation.from_rotvec(rng.normal(0.0, np.radians(cfg.jitter_deg), 3)).as_matrix()
        poses[i, :3, :3] = R @ jit
        poses[i, :3, 3] = centres[i]
        poses[i, 3, 3] = 1.0
    return poses


# ----------------------------------------------------------------------------- renderer


@dataclass
class Frame:
    """One rendered frame."""

    image: np.ndarray
    """(H,W,3) uint8 RGB."""
    depth_mm: np.ndarray
    """(H,W) float32 z-depth along the optical axis, 0 where invalid."""
    valid: np.ndarray
    """(H,W) bool: inside the field of view and the ray hit the wall."""
    exposure: float
    """Exposure gain applied."""


class Renderer:
    """Ray-casts the airway from an endoscope with a tip light; texture from :class:`MucosaTexture`."""

    def __init__(self, airway: Airway, intr: Intrinsics, cfg: EndoscopeConfig, texture: MucosaTexture, seed: int):
        from pipeline._o3d import o3d

        self.cfg, self.intr, self.texture = cfg, intr, texture
        self.offset = airway.vertices_mm.mean(0)
        self.scene = o3d.t.geometry.RaycastingScene()
        v = airway.vertices_mm
        f = airway.faces
        self.scene.add_triangles(o3d.core.Tensor((v - self.offset).astype(np.float32)),
                                 o3d.core.Tensor(f.astype(np.uint32)))
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, f[:, k], fn)  # area-weighted vertex normals (into the lumen)
        self.vertex_normals = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        self.vertices, self.faces = v, f
        self.mask = fov_mask(cfg)
        self.rays_cam, self.flat = pixel_rays(intr, self.mask)
        h, w = cfg.height, cfg.width
        v_, u_ = np.divmod(self.flat, w)
        rho = np.hypot(u_ - (w - 1) / 2.0, v_ - (h - 1) / 2.0) / circle_radius_px(cfg)
        self.vignette = (1.0 - cfg.vignetting * rho**2).astype(np.float64)
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 31337]))
        self._exposure = None

    def cast(self, T_ct_from_camera: np.ndarray) -> dict:
        """Cast this pose's rays: t (K,) Euclidean distance (inf = miss), face ids, barycentrics, points."""
        from pipeline._o3d import o3d

        R, c = T_ct_from_camera[:3, :3], T_ct_from_camera[:3, 3]
        d = self.rays_cam @ R.T
        rays = np.concatenate([np.broadcast_to(c - self.offset, d.shape), d], 1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        t = ans["t_hit"].numpy().astype(np.float64)
        fid = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        return {"t": t, "hit": hit, "fid": fid, "uv": uv, "dirs": d, "centre": c}

    def render(self, T_ct_from_camera: np.ndarray, T_ct_from_previous: np.ndarray | None = None) -> Frame:
        """Render one frame; ``T_ct_from_previous`` (the previous frame's pose) drives the motion blur."""
        cfg = self.cfg
        h, w = cfg.height, cfg.width
        r = self.cast(T_ct_from_camera)
        hit, t = r["hit"], r["t"]
        fid, uv = r["fid"][hit], r["uv"][hit]
        tri = self.faces[fid]
        bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
        # hit points from the barycentrics (double precision, exactly on the mesh)
        pts = np.einsum("ij,ijk->ik", bary, self.vertices[tri])
        nrm = np.einsum("ij,ijk->ik", bary, self.vertex_normals[tri])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        to_cam = r["centre"] - pts
        dist = np.linalg.norm(to_cam, axis=1)
        l = to_cam / dist[:, None]
        cos = np.abs(np.einsum("ij,ij->i", nrm, l))  # light at the tip: half vector = view = light
        alb = self.texture.albedo(pts)
        fall = cfg.light_power * 100.0 / (dist**2 + cfg.light_falloff_offset_mm**2)
        spec = cfg.specular * cos**cfg.shininess
        if cfg.wet_specular > 0:
            # the wet film follows the micro-relief: only the sharp lobe sees the bumped normal
            # (the diffuse shading of a smooth mucosa barely shows it)
            # (only near-facing points can light up: the relief tilts normals by well under 60 deg)
            near = np.nonzero(cos > 0.5)[0]
            cos_b = np.abs(np.einsum("ij,ij->i", self.texture.bump_normals(pts[near], nrm[near]), l[near]))
            spec = spec.copy()
            spec[near] += cfg.wet_specular * cos_b**cfg.wet_shininess
        lin = alb * (cos * fall)[:, None] + (spec * fall)[:, None] + cfg.ambient * alb
        img = np.zeros((len(t), 3))
        img[hit] = lin
        img *= self.vignette[:, None]
        gain = 1.0
        if cfg.auto_exposure and hit.any():
            # exposure from the diffuse image: a highlight does not darken the frame, it saturates
            lum = (img[hit] - (spec * fall)[:, None] * self.vignette[hit, None]).max(1) if cfg.wet_specular > 0 \
                else img[hit].max(1)  # the brightest channel (red) should not clip over large areas
            g = cfg.exposure_target / max(np.percentile(lum, 98), 1e-6)
            self._exposure = g if self._exposure is None else math.exp(0.6 * math.log(self._exposure) + 0.4 * math.log(g))
            gain = self._exposure
        full = np.zeros((h * w, 3))
        full[self.flat] = np.clip(img * gain, 0.0, 1.0)
        full = full.reshape(h, w, 3)
        if cfg.motion_blur > 0 and T_ct_from_previous is not None:
            full = self._motion_blur(full, pts, self.flat[hit], T_ct_from_camera, T_ct_from_previous)
        if cfg.optical_blur_px > 0:
            full = cv2.GaussianBlur(full, (0, 0), cfg.optical_blur_px)
        if cfg.sharpen > 0:
            # the video processor's edge enhancement (unsharp mask in display space), before the
            # sensor noise is added so that the noise is not amplified twice
            disp = full ** (1.0 / cfg.gamma)
            disp = disp + cfg.sharpen * (disp - cv2.GaussianBlur(disp, (0, 0), cfg.sharpen_sigma_px))
            img = np.clip(disp.reshape(-1, 3)[self.flat], 0.0, 1.0)
        else:
            img = full.reshape(-1, 3)[self.flat] ** (1.0 / cfg.gamma)
        img += self.rng.normal(0.0, cfg.noise_sigma, img.shape)
        out = np.zeros((h * w, 3), np.uint8)
        out[self.flat] = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
        depth = np.zeros(h * w, np.float32)
        zdir = self.rays_cam[:, 2]
        depth[self.flat[hit]] = (t[hit] * zdir[hit]).astype(np.float32)
        valid = np.zeros(h * w, bool)
        valid[self.flat[hit]] = True
        return Frame(out.reshape(h, w, 3), depth.reshape(h, w), valid.reshape(h, w), gain)

    def _motion_blur(self, img: np.ndarray, pts: np.ndarray, flat_hit: np.ndarray, T_now: np.ndarray,
                     T_prev: np.ndarray) -> np.ndarray:
        """Average ``img`` (H,W,3 linear) along each pixel's image motion during the shutter time.

        A wall point seen at pixel p now was at pixel p' at the pose ``motion_blur`` of the way back
        to the previous pose (interpolated linearly in position, spherically in rotation); the pixel
        integrates the image over the segment p -> p' (approximated by sampling this frame there).
        """
        from scipy.spatial.transform import Rotation, Slerp

        cfg = self.cfg
        h, w = cfg.height, cfg.width
        a = float(np.clip(cfg.motion_blur, 0.0, 1.0))
        rots = Rotation.from_matrix(np.stack([T_now[:3, :3], T_prev[:3, :3]]))
        R_b = Slerp([0.0, 1.0], rots)([a]).as_matrix()[0]
        c_b = (1 - a) * T_now[:3, 3] + a * T_prev[:3, 3]
        p_cam = (pts - c_b) @ R_b  # camera coordinates at the start of the shutter
        ok = p_cam[:, 2] > 1e-3
        uv_b = np.full((len(pts), 2), np.nan)
        if self.intr.model == "PINHOLE":  # direct (cv2.projectPoints costs more than the blur)
            q = p_cam[ok]
            uv_b[ok] = np.stack([self.intr.fx * q[:, 0] / q[:, 2] + self.intr.cx,
                                 self.intr.fy * q[:, 1] / q[:, 2] + self.intr.cy], 1)
        else:
            uv_b[ok] = project_points(self.intr, p_cam[ok])
        v0, u0 = np.divmod(flat_hit, w)
        du = np.zeros((h, w), np.float32)
        dv = np.zeros((h, w), np.float32)
        good = np.isfinite(uv_b).all(1)
        du.flat[flat_hit[good]] = uv_b[good, 0] - u0[good]
        dv.flat[flat_hit[good]] = uv_b[good, 1] - v0[good]
        # clamp: a point that flies past the lens would smear across the frame
        lim = 0.1 * max(h, w)
        du, dv = np.clip(du, -lim, lim), np.clip(dv, -lim, lim)
        gu, gv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        n = max(int(cfg.motion_blur_samples), 2)
        src = img.astype(np.float32)
        acc = np.zeros_like(src)
        for k in range(n):
            f = k / (n - 1)
            acc += cv2.remap(src, gu + f * du, gv + f * dv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        out = acc / n
        return out.astype(np.float64)
