"""Acceptance: SfM on a 60-frame 320x256 phantom video recovers the true camera centres.

Registers >= 95 % of the frames and, after a similarity fit to the true centres, RMS <= 0.2 mm;
for the procedural airway and for a phantom made from the real CT-derived airway mesh.
"""

from __future__ import annotations

import pytest

from pipeline.phantom import run
from pipeline.phantom.config import PhantomConfig

from .conftest import real_airway_paths
from .sfm_helpers import sfm_accuracy


def _cfg(seed: int) -> PhantomConfig:
    cfg = PhantomConfig(seed=seed)
    cfg.endoscope.frames = 60
    cfg.endoscope.width, cfg.endoscope.height = 320, 256
    cfg.write_ct = False  # checked in test_ct
    return cfg


@pytest.mark.slow
def test_sfm_on_the_procedural_phantom(tmp_path):
    cfg = _cfg(seed=11)
    run(cfg, out_dir=tmp_path / "phantom")
    frac, rms, n = sfm_accuracy(tmp_path / "phantom", tmp_path / "sfm")
    assert frac >= 0.95, f"registered {n} of 60"
    assert rms <= 0.2, f"camera centre RMS {rms:.3f} mm after a similarity fit"


@pytest.mark.slow
def test_sfm_on_the_real_airway_phantom(tmp_path):
    paths = real_airway_paths()
    cfg = _cfg(seed=12)
    cfg.path.start_mm = 120.0  # the trachea, below the glottis
    run(cfg, out_dir=tmp_path / "phantom", mesh=paths, mesh_units="cm")
    frac, rms, n = sfm_accuracy(tmp_path / "phantom", tmp_path / "sfm")
    assert frac >= 0.95, f"registered {n} of 60"
    assert rms <= 0.2, f"camera centre RMS {rms:.3f} mm after a similarity fit"
