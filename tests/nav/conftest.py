"""Scaffolding for the navigation tests: true phantom camera paths, their tracker files, and run
folders whose SfM cameras are the true cameras in an unknown similarity frame (an exact SfM)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import invert, make_similarity, random_rotation
from pipeline.io_utils import write_json

FPS = 25.0


@dataclass
class TrackedPath:
    phantom_dir: Path
    """Folder holding ``tracker/`` and ``ground_truth/tracker.json`` as the phantom writes them."""
    run_dir: Path
    """A run folder with ``frames/frames.json`` and ``sfm/cameras.json``."""
    T_ct_from_camera: np.ndarray
    """(N,4,4) true poses of every source frame."""
    keyframes: np.ndarray
    """Source indices of the keyframes that SfM registered."""
    T_cloud_from_ct: np.ndarray
    """The similarity of the SfM frame (its scale is the truth: mm -> SfM units)."""

    @property
    def true_scale_mm_per_unit(self) -> float:
        return 1.0 / float(np.cbrt(np.linalg.det(self.T_cloud_from_ct[:3, :3])))


def true_path(seed: int, frames: int, length_mm: float = 30.0, straight: bool = False) -> np.ndarray:
    """True camera poses along a procedural airway (the phantom's own path generator)."""
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.render import camera_path

    cfg = PhantomConfig(seed=seed)
    cfg.airway.target_triangles = 4000
    if straight:
        cfg.airway.bend_mm = 0.0
        cfg.path.lateral_offset = 0.0
    cfg.path.length_mm = length_mm
    return camera_path(make_airway(cfg.airway, seed), cfg.path, frames, seed)


def write_run(run_dir: Path, T_ct_from_camera: np.ndarray, keyframes: np.ndarray, T_cloud_from_ct: np.ndarray) -> Path:
    """frames.json + cameras.json of a run whose SfM found the true cameras in the frame ``cloud``."""
    frames = [{"name": f"{i:05d}", "source_index": int(i)} for i in keyframes]
    write_json(run_dir / "frames" / "frames.json", {"frames": frames})
    s = float(np.cbrt(np.linalg.det(T_cloud_from_ct[:3, :3])))
    images = []
    for i in keyframes:
        T_cloud_from_cam = T_cloud_from_ct @ T_ct_from_camera[i]
        R = T_cloud_from_cam[:3, :3] / s
        c = T_cloud_from_cam[:3, 3]
        cfw = np.eye(4)
        cfw[:3, :3], cfw[:3, 3] = R.T, -R.T @ c
        images.append({"name": f"{i:05d}", "cam_from_world": cfw.tolist(), "center": c.tolist()})
    write_json(run_dir / "sfm" / "cameras.json", {"images": images, "units": "sfm (arbitrary scale)"})
    return run_dir


def make_tracked(tmp: Path, seed: int, frames: int = 60, straight: bool = False, tracker_cfg=None) -> TrackedPath:
    from pipeline.phantom.tracker import write_tracker

    T = true_path(seed, frames, straight=straight)
    write_tracker(tmp / "phantom", T, FPS, seed, tracker_cfg)
    rng = np.random.default_rng(seed + 100)
    T_cloud_from_ct = invert(make_similarity(rng.uniform(2.0, 20.0), random_rotation(rng), rng.normal(size=3) * 30))
    keyframes = np.arange(0, frames, 1 + seed % 2)  # every frame, or every second one
    write_run(tmp / "run", T, keyframes, T_cloud_from_ct)
    return TrackedPath(tmp / "phantom", tmp / "run", T, keyframes, T_cloud_from_ct)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory) -> TrackedPath:
    return make_tracked(tmp_path_factory.mktemp("tracked"), seed=0)
