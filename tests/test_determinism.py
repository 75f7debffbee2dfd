"""A stage run twice gives the same bits (docs/determinism.md states what a rerun reproduces).

The registration is the stage with the most randomness (subsampling, SO(3) samples, hundreds of
candidate starts) and the most threads (the closest-point queries): the same inputs and config
must give the same ``T_ct_from_cloud`` and the same ``aligned_cloud.ply``, also with another
``register.threads``. (The sfm stage's rerun is checked by ``tests/e2e/test_demo.py``: a resumed
demo reproduces its camera centres bit for bit.)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="module")
def case(tmp_path_factory) -> tuple[Path, Path]:
    """A partial, noisy cloud of the phantom airway under a random similarity, and the CT mesh."""
    from pipeline.ct.mesh_io import save_mesh_ply
    from pipeline.geometry import apply
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import AirwayConfig
    from tests.fixtures import registration as syn

    d = tmp_path_factory.mktemp("determinism")
    airway = make_airway(AirwayConfig(bifurcation=True, target_triangles=30_000), 0)
    tube = syn.Tube(airway.vertices_mm, airway.faces, airway.centerline_mm)
    rng = np.random.default_rng(3)
    cloud, _, _ = syn.camera_visible_cloud(tube, area_fraction=0.4, n_points=8000, noise_mm=0.1,
                                           outlier_fraction=0.1, rng=rng)
    cloud = apply(syn.random_similarity(rng), cloud)  # the cloud in its own (SfM-like) frame
    np.save(d / "cloud.npy", cloud)
    save_mesh_ply(d / "ct_mesh.ply", airway.vertices_mm, airway.faces)
    return d / "cloud.npy", d / "ct_mesh.ply"


def _register(case, out: Path, threads: int) -> tuple[np.ndarray, bytes]:
    from pipeline.register import RegisterConfig
    from pipeline.register import run as register

    cloud, ct_mesh = case
    register(RegisterConfig(threads=threads), cloud=cloud, ct_mesh=ct_mesh, out_dir=out)
    reg = json.loads((out / "registration.json").read_text(encoding="utf-8"))
    return np.array(reg["T_ct_from_cloud"]), (out / "aligned_cloud.ply").read_bytes()


def test_registration_rerun_and_thread_count_give_the_same_bits(case, tmp_path):
    T_a, ply_a = _register(case, tmp_path / "a", threads=2)
    T_b, ply_b = _register(case, tmp_path / "b", threads=2)
    T_c, ply_c = _register(case, tmp_path / "c", threads=1)
    np.testing.assert_array_equal(T_a, T_b)
    assert ply_a == ply_b
    np.testing.assert_array_equal(T_a, T_c)
    assert ply_a == ply_c
