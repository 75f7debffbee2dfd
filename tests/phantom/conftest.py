"""Shared generators for the phantom tests: small airways and tiny phantom folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_path

AIRWAY_FILES = ("pharynx.stl.gz", "larynx.stl.gz", "trachea.stl.gz")


def small_config(**endoscope):
    """A fast phantom: short procedural tube, few frames, small images."""
    from pipeline.phantom.config import PhantomConfig

    cfg = PhantomConfig(seed=3)
    cfg.airway.length_mm = 70.0
    cfg.airway.target_triangles = 20_000
    cfg.path.start_mm = 8.0
    cfg.path.length_mm = 12.0
    cfg.endoscope.frames = 5
    cfg.endoscope.width, cfg.endoscope.height = 128, 104
    for k, v in endoscope.items():
        setattr(cfg.endoscope, k, v)
    return cfg


def real_airway_paths() -> list[Path]:
    """The CT-derived pharynx + larynx + trachea (cm), entry first; skips when absent."""
    d = shared_path("upper-airway-pd01")
    return [d / n for n in AIRWAY_FILES]


def ray_hits(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, dirs: np.ndarray, chunk: int = 64):
    """Independent oracle: first hit (distance along unit ``dirs``, face id; inf/-1 on a miss).

    Brute-force Moller-Trumbore over every triangle in numpy (no Open3D, no acceleration structure).
    """
    v0 = vertices[faces[:, 0]]
    e1 = vertices[faces[:, 1]] - v0
    e2 = vertices[faces[:, 2]] - v0
    t_out = np.full(len(origins), np.inf)
    f_out = np.full(len(origins), -1)
    for a in range(0, len(origins), chunk):
        o = origins[a:a + chunk, None, :]
        d = dirs[a:a + chunk, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("rfk,fk->rf", p, e1)
        inv = 1.0 / np.where(np.abs(det) < 1e-15, np.nan, det)
        s = o - v0[None]
        u = np.einsum("rfk,rfk->rf", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("rfk,rfk->rf", d, q) * inv
        t = np.einsum("fk,rfk->rf", e2, q) * inv
        ok = (u >= -1e-12) & (v >= -1e-12) & (u + v <= 1 + 1e-12) & (t > 1e-9)
        t = np.where(ok, t, np.inf)
        i = np.argmin(t, axis=1)
        tm = t[np.arange(len(t)), i]
        t_out[a:a + chunk] = tm
        f_out[a:a + chunk] = np.where(np.isfinite(tm), i, -1)
    return t_out, f_out


@pytest.fixture(scope="session")
def small_airway():
    from pipeline.phantom.anatomy import make_airway

    return make_airway(small_config().airway, seed=3)


@pytest.fixture(scope="session")
def real_airway():
    from pipeline.phantom.anatomy import load_airway_mesh

    return load_airway_mesh(real_airway_paths(), "cm")


@pytest.fixture(scope="session")
def tiny_phantom(tmp_path_factory) -> Path:
    """A 5-frame 128x104 phantom folder with its CT volume."""
    from pipeline.phantom import run

    out = tmp_path_factory.mktemp("phantom") / "tiny"
    run(small_config(), out_dir=out)
    return out
