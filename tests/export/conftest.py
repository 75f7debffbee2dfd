"""A registered run folder made by the project's own stages' writers: a phantom airway as the CT,
the part of its wall the cameras see as the dense cloud and surface in an unknown similarity frame,
the true cameras as SfM, the exact registration, and the report stage's error maps."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import apply, invert, make_similarity, random_rotation
from pipeline.io_utils import write_json


@dataclass
class RegisteredRun:
    run_dir: Path
    T_ct_from_cloud: np.ndarray
    T_ct_from_camera: np.ndarray
    """(K,4,4) true poses of the registered keyframes."""
    keyframes: np.ndarray
    cloud_points: np.ndarray
    """(N,3) the dense cloud in its own frame."""


def make_registered_run(root: Path, seed: int = 0) -> RegisteredRun:
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.render import camera_path
    from pipeline.report import ReportConfig
    from pipeline.report import run as report
    from pipeline.io.ply import write_ply
    from tests.nav.conftest import write_run

    cfg = PhantomConfig(seed=seed)
    cfg.airway.target_triangles = 6000
    cfg.path.length_mm = 20.0
    airway = make_airway(cfg.airway, seed)
    poses = camera_path(airway, cfg.path, 12, seed)
    run = root / "run"
    ct = airway.save_ply(run / "ct" / "ct_mesh.ply")
    write_json(run / "ct" / "ct.json", {"source_kind": "mesh", "units": "mm"})
    rng = np.random.default_rng(seed)
    T_ct_from_cloud = make_similarity(rng.uniform(2, 10), random_rotation(rng), rng.normal(size=3) * 40)
    T_cloud_from_ct = invert(T_ct_from_cloud)
    keyframes = np.arange(12)
    write_run(run, poses, keyframes, T_cloud_from_ct)
    # the wall the cameras pass: faces whose centre lies within 14 mm of a camera centre
    V, F = airway.vertices_mm, airway.faces
    centre = V[F].mean(axis=1)
    near = np.min(np.linalg.norm(centre[:, None] - poses[None, :, :3, 3], axis=2), axis=1) < 14.0
    used = np.unique(F[near])
    remap = -np.ones(len(V), np.int64)
    remap[used] = np.arange(len(used))
    surf_V, surf_F = apply(T_cloud_from_ct, V[used]), remap[F[near]]
    write_ply(run / "dense" / "surface.ply", surf_V, faces=surf_F)
    pts_ct = V[used] + rng.normal(size=(len(used), 3)) * 0.1
    cloud = apply(T_cloud_from_ct, pts_ct)
    write_ply(run / "dense" / "cloud.ply", cloud, scalars={"confidence": rng.uniform(0, 1, len(cloud))})
    write_json(run / "register" / "registration.json", {"T_ct_from_cloud": T_ct_from_cloud, "success": True})
    rcfg = ReportConfig()
    report(rcfg, out_dir=run / "report", cloud=run / "dense" / "cloud.ply", ct_mesh=ct,
           registration=run / "register" / "registration.json", surface=run / "dense" / "surface.ply",
           cameras=run / "sfm" / "cameras.json")
    return RegisteredRun(run, T_ct_from_cloud, poses[keyframes], keyframes, cloud)


@pytest.fixture(scope="session")
def registered_run(tmp_path_factory) -> RegisteredRun:
    return make_registered_run(tmp_path_factory.mktemp("slicer"))
