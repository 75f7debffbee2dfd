"""Pairing tracker samples with frames: exact index lookup, linear/slerp interpolation, gaps, ranges."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError
from pipeline.nav.match import interpolate_poses, match_frames
from pipeline.nav.tracker_io import TrackerPoses


def _uniform_motion(t: np.ndarray) -> np.ndarray:
    """Constant velocity and constant angular velocity: linear/slerp interpolation is exact on it."""
    T = np.tile(np.eye(4), (len(t), 1, 1))
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    T[:, :3, :3] = (Rotation.from_rotvec(np.outer(t * 0.7, axis)) * Rotation.from_euler("xyz", [10, 20, 30], degrees=True)).as_matrix()
    T[:, :3, 3] = np.outer(t, [12.0, -3.0, 5.0]) + [100, 20, -40]
    return T


def test_interpolation_exact_on_uniform_motion():
    keys = np.sort(np.random.default_rng(0).uniform(0, 4, 120))
    keys[0], keys[-1] = 0.0, 4.0
    q = np.linspace(0.1, 3.9, 37)
    ok, T, reasons = interpolate_poses(keys, _uniform_motion(keys), q, max_gap=1.0)
    assert ok.all() and not any(reasons)
    np.testing.assert_allclose(T, _uniform_motion(q), atol=1e-9)


def test_timestamp_matching_with_offset_and_out_of_range():
    keys = 1000.0 + np.arange(0, 2.0, 1 / 40)
    poses = TrackerPoses(None, "time", keys, _uniform_motion(keys - 1000.0), "mm")
    src = np.arange(0, 75, 3)  # 25 fps: frames up to 2.96 s, the tracker stops at 1.975 s
    m = match_frames(poses, src, frame_rate_hz=25.0, time_offset_s=1000.0)
    t = src / 25.0
    assert np.array_equal(m.indices, np.flatnonzero(t <= keys[-1] - 1000.0))
    np.testing.assert_allclose(m.T_tracker_from_sensor, _uniform_motion(t[m.indices]), atol=1e-9)
    assert all("outside" in why for why in m.unmatched.values()) and len(m.unmatched) == len(src) - len(m.indices)


def test_dropout_is_not_bridged():
    keys = np.concatenate([np.arange(0, 1, 0.025), np.arange(1.6, 3, 0.025)])
    poses = TrackerPoses(None, "time", keys, _uniform_motion(keys), "mm")
    m = match_frames(poses, np.array([10, 30, 50]), frame_rate_hz=25.0)  # 0.4 s, 1.2 s (in the gap), 2.0 s
    assert m.indices.tolist() == [0, 2] and "dropout" in m.unmatched[1]


def test_index_matching_and_mode_errors():
    keys = np.array([0, 2, 4, 6], float)
    poses = TrackerPoses(None, "frame", keys, _uniform_motion(keys), "mm")
    m = match_frames(poses, np.array([2, 3, 6]))
    assert m.indices.tolist() == [0, 2] and "frame 3" in m.unmatched[1]
    np.testing.assert_array_equal(m.T_tracker_from_sensor, poses.T_tracker_from_sensor[[1, 3]])
    with pytest.raises(InputError, match="timestamp|frame column"):
        match_frames(poses, np.array([2]), mode="timestamp", frame_rate_hz=25)
    timed = TrackerPoses(None, "time", keys, _uniform_motion(keys), "mm")
    with pytest.raises(InputError, match="frame_rate_hz"):
        match_frames(timed, np.array([2]), frame_rate_hz=0.0)
