"""Pairing tracker samples with keyframes: by frame index, or by time (linear position, slerp)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from pipeline.errors import InputError
from pipeline.nav.tracker_io import TrackerPoses


@dataclass
class Matched:
    """Tracker poses at keyframes."""

    indices: np.ndarray
    """(M,) positions into the queried keyframe list that got a pose."""
    T_tracker_from_sensor: np.ndarray
    """(M,4,4) rigid, mm."""
    unmatched: dict[int, str]
    """Queried position -> why it got no pose."""


def interpolate_poses(keys: np.ndarray, T: np.ndarray, query: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Poses at ``query`` times: linear in position, slerp in rotation between the two bracketing samples.

    Returns (ok mask (Q,), poses (ok.sum(),4,4), reasons (Q,) '' where ok).
    """
    keys = np.asarray(keys, np.float64)
    query = np.asarray(query, np.float64)
    ok = (query >= keys[0]) & (query <= keys[-1])
    reasons = ["" if o else f"t={q:.3f} s outside the tracker's [{keys[0]:.3f}, {keys[-1]:.3f}] s" for q, o in zip(query, ok)]
    j = np.clip(np.searchsorted(keys, query, side="right") - 1, 0, len(keys) - 2)
    gap = keys[j + 1] - keys[j]
    exact = np.isclose(query, keys[j]) | np.isclose(query, keys[j + 1])
    dropout = ok & (gap > max_gap) & ~exact
    for i in np.flatnonzero(dropout):
        reasons[i] = f"tracker dropout: {gap[i]:.3f} s between the samples around t={query[i]:.3f} s"
    ok &= ~dropout
    out = np.tile(np.eye(4), (int(ok.sum()), 1, 1))
    if ok.any():
        rot = Rotation.from_matrix(T[:, :3, :3])
        slerp = Slerp(keys, rot)
        qk = query[ok]
        out[:, :3, :3] = slerp(qk).as_matrix()
        jj = j[ok]
        a = ((qk - keys[jj]) / (keys[jj + 1] - keys[jj]))[:, None]
        out[:, :3, 3] = (1 - a) * T[jj, :3, 3] + a * T[jj + 1, :3, 3]
    return ok, out, reasons


def match_frames(
    poses: TrackerPoses,
    source_indices: np.ndarray,
    *,
    mode: str = "auto",
    frame_rate_hz: float = 0.0,
    time_offset_s: float = 0.0,
    max_gap_s: float = 0.25,
) -> Matched:
    """Tracker poses of the keyframes with the given source frame indices.

    ``mode`` 'index' pairs the CSV's ``frame`` column with the source index exactly; 'timestamp'
    interpolates at ``time_offset_s + index / frame_rate_hz``; 'auto' follows the CSV's column.
    """
    src = np.asarray(source_indices, np.int64)
    if mode not in ("auto", "index", "timestamp"):
        raise InputError(f"tracker.match {mode!r} unknown; use auto, index or timestamp")
    if mode == "auto":
        mode = "index" if poses.key_kind == "frame" else "timestamp"
    if mode == "index":
        if poses.key_kind != "frame":
            raise InputError(f"tracker file {poses.path} has times, not a frame column; use tracker.match=timestamp")
        lookup = {int(k): i for i, k in enumerate(poses.keys)}
        hit = [lookup.get(int(s)) for s in src]
        idx = np.array([i for i, h in enumerate(hit) if h is not None], np.int64)
        T = poses.T_tracker_from_sensor[[h for h in hit if h is not None]] if len(idx) else np.zeros((0, 4, 4))
        unmatched = {i: f"frame {int(s)} not in the tracker file (frames {int(poses.keys[0])}..{int(poses.keys[-1])})"
                     for i, (s, h) in enumerate(zip(src, hit)) if h is None}
        return Matched(idx, T, unmatched)
    if poses.key_kind != "time":
        raise InputError(f"tracker file {poses.path} has a frame column, not times; use tracker.match=index")
    if not frame_rate_hz > 0:
        raise InputError("timestamp matching needs the video's frame rate; set tracker.frame_rate_hz (frames/s)")
    t = time_offset_s + src / frame_rate_hz
    ok, T, reasons = interpolate_poses(poses.keys, poses.T_tracker_from_sensor, t, max_gap_s)
    return Matched(np.flatnonzero(ok), T, {i: r for i, r in enumerate(reasons) if r})
