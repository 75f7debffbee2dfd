"""Shared scenes for the dense tests: an analytic textured plane and a small phantom run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.dense.views import SparseModel, View
from tests.conftest import make_small_phantom


def plane_texture(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Smooth analytic albedo on the plane (sum of sines), 0..255."""
    rng = np.random.default_rng(7)
    out = np.zeros_like(X)
    for _ in range(12):
        f = rng.uniform(15, 60)
        a = rng.uniform(0, np.pi)
        ph = rng.uniform(0, 2 * np.pi)
        out += np.sin(f * (np.cos(a) * X + np.sin(a) * Y) + ph)
    return 128 + 110 * out / 12 * 3 / np.sqrt(3)


def render_plane(K: np.ndarray, cam_from_world: np.ndarray, h: int, w: int, n: np.ndarray, c: float):
    """Image and depth of the plane {x : n.x = c} (world) seen by a camera (COLMAP pixel centres)."""
    v, u = np.mgrid[:h, :w].astype(np.float64) + 0.5
    rays_c = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -R.T @ t
    rays_w = R.T @ rays_c
    s = (c - n @ centre) / (n @ rays_w)  # ray parameter = depth since rays_c has z = 1
    P = centre[:, None] + rays_w * s
    img = np.clip(plane_texture(P[0], P[1]), 0, 255).reshape(h, w).astype(np.float32)
    return img, s.reshape(h, w)


def pose(tx=0.0, ty=0.0, tz=0.0, yaw_deg=0.0) -> np.ndarray:
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = R
    centre = np.array([tx, ty, tz])
    T[:3, 3] = -R @ centre
    return T


def plane_model(centres, n=(0.0, 0.0, 1.0), c=2.0, h=64, w=80, f=70.0):
    """A SparseModel of cameras at ``centres`` looking down +z at a textured plane."""
    n = np.asarray(n, float)
    n = n / np.linalg.norm(n)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    views, depths = [], []
    for i, ctr in enumerate(centres):
        T = pose(*ctr)
        img, d = render_plane(K, T, h, w, n, c)
        views.append(
            View(
                name=f"{i:05d}",
                K=K.copy(),
                cam_from_world=T,
                gray=img,
                color=np.dstack([img] * 3).astype(np.uint8),
                mask=np.ones((h, w), bool),
                point_ids=np.zeros(0, np.int64),
            )
        )
        depths.append(d)
    return SparseModel(views=views, points=np.zeros((0, 3)), point_index={}, colmap_size=(w, h)), depths


@pytest.fixture(scope="session")
def small_phantom_run(tmp_path_factory):
    """A 20-frame 320x256 phantom run through frames and sfm (shared by the dense tests)."""
    from pipeline.frames import FramesConfig
    from pipeline.frames import run as frames
    from pipeline.sfm import SfmConfig
    from pipeline.sfm import run as sfm

    root = tmp_path_factory.mktemp("phantom_run")
    make_small_phantom(root / "ph", seed=3, frames=20, path_length_mm=10.0)
    frames(FramesConfig(), source=root / "ph" / "frames", intrinsics=root / "ph" / "intrinsics.yaml",
           out_dir=root / "frames", mask=root / "ph" / "mask.png")
    sfm(SfmConfig(), frames_dir=root / "frames", out_dir=root / "sfm")
    return Path(root)


@pytest.fixture
def plane_scene():
    """Factory: ``plane_scene(*centres, n=..., c=...)`` -> (SparseModel, true depth maps)."""

    def make(*centres, n=(0.0, 0.0, 1.0), c=2.0):
        return plane_model(centres, n=n, c=c)

    return make
