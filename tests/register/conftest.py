"""Shared generators of the registration tests: airways, partial clouds, random similarities."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from pipeline.register import solvers as sv
from pipeline.register.matching import Target
from pipeline.register.tree import build_tree
from tests.fixtures import registration as syn


@dataclass
class Problem:
    """A registration trial with ground truth."""

    cloud: np.ndarray
    """(N,3) cloud in its own units (noise and outliers included)."""
    truth_ct: np.ndarray
    """(n_in,3) noise-free CT surface points of the inliers."""
    truth_cloud: np.ndarray
    """The same points in the cloud's frame."""
    T_true: np.ndarray
    """The true ``T_ct_from_cloud``."""


def make_problem(tube: syn.Tube, seed: int, *, n_points: int = 20000, noise_mm: float = 0.1,
                 outlier_fraction: float = 0.2, fraction=(0.3, 0.6)) -> Problem:
    rng = np.random.default_rng(seed)
    frac = rng.uniform(*fraction)
    cloud, truth, _ = syn.camera_visible_cloud(tube, area_fraction=frac, n_points=n_points, noise_mm=noise_mm,
                                               outlier_fraction=outlier_fraction, rng=rng)
    A = syn.random_similarity(rng)
    return Problem(sv.apply(A, cloud), truth, sv.apply(A, truth), sv.invert_similarity(A))


def max_error_mm(T: np.ndarray, p: Problem) -> float:
    """Largest distance of the registered ground-truth points from their true CT positions."""
    return float(np.max(np.linalg.norm(sv.apply(T, p.truth_cloud) - p.truth_ct, axis=1)))


@dataclass
class Scene:
    tube: syn.Tube
    tree: object
    target: Target


def _scene(tube: syn.Tube) -> Scene:
    tree = build_tree(tube.vertices, tube.faces)
    return Scene(tube, tree, Target.from_mesh(tube.vertices, tube.faces, tree))


@pytest.fixture(scope="session")
def phantom_scene() -> Scene:
    """The phantom's procedural airway (bent, with its bifurcation), ~60k triangles."""
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import AirwayConfig

    a = make_airway(AirwayConfig(bifurcation=True, target_triangles=60_000), 0)
    return _scene(syn.Tube(a.vertices_mm, a.faces, a.centerline_mm))


@pytest.fixture(scope="session")
def tube_scene() -> Scene:
    """An independent bent, bifurcating tube (this package's own generator), ~40k triangles."""
    return _scene(syn.bent_bifurcating_airway(40_000, seed=0))


@pytest.fixture(scope="session")
def airway_scene() -> Scene:
    """The real upper airway (PD01 pharynx + larynx + trachea, centimetres -> mm)."""
    from pipeline.ct.clean import clean_mesh
    from pipeline.ct.mesh_io import load_ct_mesh
    from tests.conftest import shared_path

    base = shared_path("upper-airway-pd01")
    parts = [load_ct_mesh(base / f"{n}.stl.gz", "cm") for n in ("pharynx", "larynx", "trachea")]
    V = np.vstack([p[0] for p in parts])
    off = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    F = np.vstack([p[1] + o for p, o in zip(parts, off)])
    V, F, _ = clean_mesh(V, F, name="upper airway")
    return _scene(syn.Tube(V, F, syn.centreline_of_tube(V)))
