"""Configuration of the ``tracker`` stage (navigation-system poses of the endoscope)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class TrackerConfig:
    """Tracker poses of the endoscope: matching to the keyframes, metric scale and the CT prior."""

    poses_file: str = ""
    """Tracker pose CSV ('' = none; ``endorecon run --tracker FILE`` sets it). One row per sample:
    ``frame`` (source frame index) or ``time_s``/``time_ms``/``time_us`` (tracker clock), then
    ``x y z qw qx qy qz`` or ``m00 .. m33`` (4x4 row-major, or the first 12): the pose
    ``T_tracker_from_sensor``."""
    hand_eye_file: str = ""
    """4x4 rigid ``T_sensor_from_camera`` (text, 4 rows of 4 numbers; OpenCV camera axes), '' = the
    sensor is the camera (identity)."""
    ct_from_tracker_file: str = ""
    """4x4 rigid ``T_ct_from_tracker`` (text; e.g. from fiducial registration), '' = unknown (no
    registration prior)."""
    units: Literal["mm", "cm", "m"] = "mm"
    """Units of the tracker positions and of the translations of both 4x4 files: 'mm', 'cm' or 'm'
    (a ``# units: X`` comment line in the CSV overrides it)."""
    match: Literal["auto", "index", "timestamp"] = "auto"
    """Pairing of tracker samples with keyframes: 'index' (the CSV's ``frame`` column is the source
    frame index), 'timestamp' (interpolated at the frame times: linear position, slerp rotation),
    'auto' (whichever column the CSV has)."""
    frame_rate_hz: float = 0.0
    """Frame rate of the video for timestamp matching, frames/s (0 = read it from the video)."""
    time_offset_s: float = 0.0
    """Tracker-clock time of source frame 0, s: frame i is at ``time_offset_s + i / frame_rate_hz``."""
    time_offset_search_s: float = 0.0
    """Estimate the clocks' offset within +- this of ``time_offset_s`` (s; 0 = take it as exact):
    the offset whose similarity fit agrees best with the images (lowest median residual) is used and
    reported. Needs motion that varies (turns, roll); on a straight, steady push it is not observable."""
    max_gap_s: float = 0.25
    """A frame whose two bracketing tracker samples are further apart than this is not matched
    (a dropout of the tracker), s."""
    min_matched_fraction: float = 0.5
    """Fail (exit 2) when fewer than this fraction of the registered keyframes get a tracker pose
    (the clocks do not overlap)."""
    accuracy_mm: float = 0.5
    """Stated accuracy of the tracked camera positions, RMS 3-D, mm (sets the fit's weights, its
    outlier test and the prior's tolerance)."""
    accuracy_deg: float = 0.5
    """Stated accuracy of the tracked orientations, RMS angle, degrees."""
    ct_from_tracker_accuracy_mm: float = 2.0
    """Stated accuracy of ``T_ct_from_tracker`` (fiducial registration error near the anatomy), mm."""
    ct_from_tracker_accuracy_deg: float = 3.0
    """Stated rotation accuracy of ``T_ct_from_tracker``, degrees."""
    max_residual_mm: float = 2.0
    """A tracker whose inlier RMS residual against the SfM camera centres exceeds this (after the
    similarity fit) disagrees with the images: reported, its scale and prior are not used, mm."""
    max_rotation_residual_deg: float = 3.0
    """The same bound for the median orientation residual, degrees."""
    min_inlier_fraction: float = 0.7
    """A fit that keeps fewer than this fraction of the matched keyframes as inliers is not trusted."""
    outlier_k: float = 4.0
    """A sample is an outlier when its residual exceeds this many robust RMS (at least the stated
    accuracy) of the inliers."""
    use_prior: bool = True
    """Pass ``T_ct_from_tracker`` composed with the tracker similarity to the registration as its
    initial transform with a tolerance from the stated accuracies (when the tracker is trusted)."""
