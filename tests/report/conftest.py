"""Synthetic scenes for the report tests: a tube CT mesh with exact normals and clouds at known offsets."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.report.ply import write_ply


@dataclass
class Tube:
    """Open cylinder of radius ``radius_mm`` along z; normals point to the axis (into the lumen)."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    radius_mm: float
    n_theta: int
    z: np.ndarray

    @property
    def face_normals_in(self) -> np.ndarray:
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        c = tri.mean(axis=1)
        flip = np.einsum("nd,nd->n", n, c * [1, 1, 0]) > 0  # pointing away from the axis
        n[flip] *= -1
        return n

    @property
    def centroids(self) -> np.ndarray:
        return self.vertices[self.faces].mean(axis=1)


def make_tube(radius_mm=10.0, length_mm=60.0, n_theta=48, n_z=25) -> Tube:
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    z = np.linspace(-length_mm / 2, length_mm / 2, n_z)
    T, Z = np.meshgrid(th, z, indexing="xy")  # (n_z, n_theta)
    V = np.stack([radius_mm * np.cos(T), radius_mm * np.sin(T), Z], axis=-1).reshape(-1, 3)
    idx = np.arange(n_z * n_theta).reshape(n_z, n_theta)
    a = idx[:-1, :]
    b = np.roll(idx, -1, axis=1)[:-1, :]
    c = np.roll(idx, -1, axis=1)[1:, :]
    d = idx[1:, :]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    N = -V * [1, 1, 0] / radius_mm
    return Tube(V, F.astype(np.int64), N, radius_mm, n_theta, z)


def brute_closest(points: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on a set of triangles (Ericson, Real-Time Collision Detection 5.1.5), brute force.

    Returns (distances (P,), closest points (P, 3)).
    """
    best_d = np.full(len(points), np.inf)
    best_p = np.zeros((len(points), 3))
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    for i, p in enumerate(points):
        ap, bp, cp = p - a, p - b, p - c
        d1, d2 = np.einsum("nd,nd->n", ab, ap), np.einsum("nd,nd->n", ac, ap)
        d3, d4 = np.einsum("nd,nd->n", ab, bp), np.einsum("nd,nd->n", ac, bp)
        d5, d6 = np.einsum("nd,nd->n", ab, cp), np.einsum("nd,nd->n", ac, cp)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        den = np.where(va + vb + vc == 0, 1.0, va + vb + vc)
        q = a + ab * (vb / den)[:, None] + ac * (vc / den)[:, None]  # interior
        with np.errstate(divide="ignore", invalid="ignore"):
            # edges
            m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
            q[m] = a[m] + ab[m] * (d1 / (d1 - d3))[m, None]
            m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
            q[m] = a[m] + ac[m] * (d2 / (d2 - d6))[m, None]
            m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            q[m] = b[m] + (c - b)[m] * w[m, None]
        # vertices
        m = (d1 <= 0) & (d2 <= 0)
        q[m] = a[m]
        m = (d3 >= 0) & (d4 <= d3)
        q[m] = b[m]
        m = (d6 >= 0) & (d5 <= d6)
        q[m] = c[m]
        dist = np.linalg.norm(q - p, axis=1)
        j = int(np.argmin(dist))
        best_d[i], best_p[i] = dist[j], q[j]
    return best_d, best_p


def similarity(scale: float, seed: int = 3) -> np.ndarray:
    """A random 4x4 similarity ``T`` (rotation from a QR, translation of ~100 mm)."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3] = scale * q
    T[:3, 3] = rng.normal(scale=100.0, size=3)
    return T


def inverse_apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (np.asarray(p) - T[:3, 3]) @ np.linalg.inv(T[:3, :3]).T


@pytest.fixture(scope="session")
def tube() -> Tube:
    return make_tube()


@dataclass
class Scene:
    root: Path
    ct: Path
    cloud: Path
    surface: Path
    cameras: Path
    registration: Path
    T: np.ndarray
    offsets_mm: np.ndarray
    """Signed distance of each cloud point to the tube (exact by construction)."""
    cloud_ct_mm: np.ndarray
    tube: Tube


def build_scene(root: Path, n_points: int = 3000, seed: int = 0) -> Scene:
    """Tube CT (mm), a cloud over its z < 0 half at known signed offsets in SfM units (scale 1/20)."""
    rng = np.random.default_rng(seed)
    tube = make_tube()
    root.mkdir(parents=True, exist_ok=True)
    write_ply(root / "ct.ply", tube.vertices, faces=tube.faces, normals=tube.normals)
    cent, fn = tube.centroids, tube.face_normals_in
    half = np.flatnonzero(cent[:, 2] < 0)
    faces = rng.choice(half, size=n_points)
    offsets = rng.uniform(-1.5, 1.5, size=n_points)
    offsets[:10] = [-7.0, 6.5, 0.0, 0.0, 1.0, -1.0, 2.5, -2.5, 3.0, -3.0]  # some beyond max_distance_mm
    offsets[1] = 6.0  # inside: stays closer to its own face than the opposite side (r = 10 - 6 = 4)
    pts_ct = cent[faces] + offsets[:, None] * fn[faces]
    T = similarity(20.0)
    pts_sfm = inverse_apply(T, pts_ct)
    colors = rng.integers(0, 256, size=(n_points, 3)).astype(np.uint8)
    normals_sfm = (-fn[faces]) @ T[:3, :3]  # any direction; rotated back in the report
    conf = rng.uniform(0, 1, n_points)
    write_ply(root / "cloud.ply", pts_sfm, normals=normals_sfm, colors=colors, scalars={"confidence": conf})
    inner = make_tube(radius_mm=9.5, length_mm=30.0, n_theta=40, n_z=10)
    sv = inner.vertices - [0, 0, 15.0]
    write_ply(root / "surface.ply", inverse_apply(T, sv), faces=inner.faces)
    cz = np.linspace(-28, -2, 12)
    centres_ct = np.stack([0.5 * np.sin(cz / 5), 0.5 * np.cos(cz / 5), cz], axis=1)
    centres = inverse_apply(T, centres_ct)
    images = []
    for i, c in enumerate(centres):
        M = np.eye(4)
        M[:3, 3] = -c
        images.append({"name": f"frame_{i:04d}.jpg", "cam_from_world": M.tolist(), "center": c.tolist()})
    (root / "cameras.json").write_text(json.dumps({"images": images}))
    # like pipeline.register: each ICP stage restarts its iteration count
    history = [{"iteration": i % 4, "stage": "coarse" if i < 4 else "fine", "rms_mm": 3.0 * 0.7 ** i + 0.8,
                "scale": 20.0 * (1 + 0.1 * 0.6 ** i), "inlier_fraction": 0.5 + 0.05 * i,
                "delta_rotation_deg": 2.0 * 0.5 ** i} for i in range(8)]
    reg = {"T_ct_from_cloud": T.tolist(), "scale": 20.0, "rms_mm": 0.9, "inlier_fraction": 0.95, "success": True,
           "confidence": 0.9, "history": history}
    (root / "registration.json").write_text(json.dumps(reg))
    return Scene(root, root / "ct.ply", root / "cloud.ply", root / "surface.ply", root / "cameras.json",
                 root / "registration.json", T, offsets, pts_ct, tube)


@pytest.fixture(scope="session")
def scene(tmp_path_factory) -> Scene:
    return build_scene(tmp_path_factory.mktemp("scene"))


@pytest.fixture(scope="session")
def report_ct(scene, tmp_path_factory):
    """The report of the scene against the CT (run once per session)."""
    from pipeline.report import ReportConfig, run

    cfg = ReportConfig(png_size_px=300, png_views=2)
    out = tmp_path_factory.mktemp("report_ct")
    res = run(cfg, out_dir=out, cloud=scene.cloud, ct_mesh=scene.ct, registration=scene.registration,
              surface=scene.surface, cameras=scene.cameras, extra_metrics={"phantom": {"rotation_error_deg": 0.1}})
    return cfg, res


@pytest.fixture(scope="session")
def report_noct(scene, tmp_path_factory):
    """The reconstruction-only report of the scene (no CT)."""
    from pipeline.report import ReportConfig, run

    cfg = ReportConfig(png_size_px=300, png_views=2)
    out = tmp_path_factory.mktemp("report_noct")
    res = run(cfg, out_dir=out, cloud=scene.cloud, surface=scene.surface, cameras=scene.cameras)
    return cfg, res
