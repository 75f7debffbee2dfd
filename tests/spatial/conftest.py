"""Shared generators for the closest-point tests (fixed seeds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.spatial import STRATEGIES
from pipeline.spatial.meshes import bent_tube

DATA_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def data_dir_or_skip(sub: str) -> Path:
    path = DATA_DIR / sub
    if not path.is_dir():
        pytest.skip(f"test data folder {path} is absent (the shared data set is not installed)")
    return DATA_DIR


@pytest.fixture(params=list(STRATEGIES), ids=list(STRATEGIES))
def strategy(request):
    """Each of the five strategy classes in turn."""
    return STRATEGIES[request.param]


def random_soup(rng, n_vertices=120, n_faces=200, scale=1.0):
    """Random vertices and random faces (overlapping, intersecting triangles)."""
    v = rng.normal(size=(n_vertices, 3)) * scale
    f = np.stack([rng.choice(n_vertices, 3, replace=False) for _ in range(n_faces)])
    return v, f


def small_tube(n_triangles=2000, **kw):
    return bent_tube(n_triangles, **kw)


def degenerate_mesh(rng):
    """A small tube plus zero-area triangles (collinear corners, repeated vertices, a triangle
    collapsed to a point) and needles (width 1e-6 of their length)."""
    v, f = small_tube(600, radius_mm=2.0, length_mm=10.0)
    n = v.shape[0]
    extra_v, extra_f = [], []
    for _ in range(40):
        a = rng.normal(size=3) * 3
        d = rng.normal(size=3)
        kind = rng.integers(0, 4)
        if kind == 0:  # collinear, third corner between or beyond the others
            pts = [a, a + d, a + d * rng.uniform(-1.5, 2.5)]
        elif kind == 1:  # two repeated corners
            pts = [a, a, a + d]
        elif kind == 2:  # all three equal
            pts = [a, a, a]
        else:  # needle
            e = np.cross(d, rng.normal(size=3))
            pts = [a, a + d, a + 0.5 * d + 1e-6 * e / np.linalg.norm(e) * np.linalg.norm(d)]
        base = n + len(extra_v)
        extra_v.extend(pts)
        extra_f.append([base, base + 1, base + 2])
    # faces that reuse one vertex index twice
    for _ in range(10):
        i, j = rng.choice(n, 2, replace=False)
        extra_f.append([i, i, j])
    return np.concatenate([v, np.asarray(extra_v)]), np.concatenate([f, np.asarray(extra_f)])


def queries_around(rng, v, f, n=300, spread=0.5):
    """Points near the surface (random surface points plus noise) and in the bounding box."""
    fi = rng.integers(0, f.shape[0], n)
    w = rng.dirichlet([1, 1, 1], n)
    on = np.einsum("nk,nkd->nd", w, v[f[fi]])
    lo, hi = v.min(0), v.max(0)
    size = float(np.linalg.norm(hi - lo))
    near = on + rng.normal(size=(n, 3)) * spread * size / 20
    box = rng.uniform(lo - 0.1 * size, hi + 0.1 * size, (n, 3))
    return np.concatenate([near, box])
