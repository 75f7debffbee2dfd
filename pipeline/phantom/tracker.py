"""The phantom's navigation tracker: what an electromagnetic tracker on the endoscope would record.

From the true camera poses of the rendered frames this writes, into ``<phantom>/tracker/``:

- ``poses.csv``: sensor poses ``T_tracker_from_sensor`` sampled at ``rate_hz`` on the tracker's own
  clock (``time_s``; video frame 0 is at ``time_offset_s``; the sample times jitter), with
  Gaussian noise of ``position_noise_mm`` RMS (3-D) and ``rotation_noise_deg`` RMS (angle);
  between frames the truth is interpolated (linear position, slerp rotation);
- ``hand_eye.txt``: the exact ``T_sensor_from_camera`` (the sensor sits behind the lens, tilted);
- ``T_ct_from_tracker.txt``: the tracker-to-CT registration as a fiducial registration would give
  it: the truth perturbed by ``ct_error_deg`` about the centroid of the camera path and
  ``ct_error_mm`` of translation (so it is known to that accuracy at the anatomy);
- ``tracker.yaml``: a partial endorecon config (``--config``) naming these files, the time offset
  and the stated accuracies;

and ``ground_truth/tracker.json`` with the true ``T_ct_from_tracker``, offset and noise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

from pipeline.io_utils import write_json, write_text


@dataclass
class PhantomTrackerConfig:
    """Noise and geometry of the phantom's simulated tracker."""

    rate_hz: float = 40.0
    """Tracker sample rate, samples/s (EM trackers: 40-70 Hz; the video is at its own rate)."""
    time_jitter: float = 0.2
    """Sample-time jitter, fraction of the sample interval (uniform +-)."""
    time_offset_s: float = 1234.5
    """Tracker-clock time of video frame 0, s (the clocks differ)."""
    position_noise_mm: float = 0.5
    """Position noise, RMS of the 3-D error, mm."""
    rotation_noise_deg: float = 0.5
    """Orientation noise, RMS angle, degrees."""
    ct_error_mm: float = 2.0
    """Translation error of the written ``T_ct_from_tracker``, mm."""
    ct_error_deg: float = 3.0
    """Rotation error of the written ``T_ct_from_tracker`` about the camera path's centroid, degrees."""
    sensor_offset_mm: tuple[float, float, float] = (2.0, -1.5, -12.0)
    """Position of the sensor in the camera frame (behind the lens), mm."""
    sensor_tilt_deg: float = 25.0
    """Rotation between the sensor axes and the camera axes, degrees."""


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    return _rigid(T[:3, :3].T, -T[:3, :3].T @ T[:3, 3])


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def write_tracker(out_dir: Path, T_ct_from_camera: np.ndarray, fps: float, seed: int,
                  cfg: PhantomTrackerConfig | None = None) -> Path:
    """Write the phantom's tracker files (see the module docstring); returns ``out_dir/tracker``."""
    cfg = cfg or PhantomTrackerConfig()
    rng = np.random.default_rng([seed, 0x7AC4])
    out_dir = Path(out_dir)
    tdir = out_dir / "tracker"
    poses = np.asarray(T_ct_from_camera, np.float64).reshape(-1, 4, 4)
    n = len(poses)
    centroid = poses[:, :3, 3].mean(0)

    # where the tracker's field generator sits: a rigid frame well away from the anatomy
    T_ct_from_tracker = _rigid(Rotation.from_rotvec(_random_axis(rng) * rng.uniform(0.3, 2.5)).as_matrix(),
                               centroid + rng.normal(size=3) * 80.0)
    T_tracker_from_ct = _inv(T_ct_from_tracker)
    T_sensor_from_camera = _inv(_rigid(Rotation.from_rotvec(_random_axis(rng) * np.radians(cfg.sensor_tilt_deg)).as_matrix(),
                                       np.asarray(cfg.sensor_offset_mm, np.float64)))

    # sample times on the video clock, covering frame 0 to the last frame
    duration = (n - 1) / fps
    k = np.arange(int(np.floor(duration * cfg.rate_hz)) + 1)
    tau = k / cfg.rate_hz + rng.uniform(-cfg.time_jitter, cfg.time_jitter, size=len(k)) / cfg.rate_hz
    tau = np.unique(np.clip(np.concatenate([[0.0], tau, [duration]]), 0.0, duration))
    frame_t = np.arange(n) / fps
    if n > 1:
        rot = Slerp(frame_t, Rotation.from_matrix(poses[:, :3, :3]))(tau).as_matrix()
        pos = np.stack([np.interp(tau, frame_t, poses[:, i, 3]) for i in range(3)], axis=1)
    else:
        rot, pos = poses[:1, :3, :3], poses[:1, :3, 3]
    T_cam_true = np.array([_rigid(r, p) for r, p in zip(rot, pos)])
    T_sensor_true = T_tracker_from_ct @ T_cam_true @ _inv(T_sensor_from_camera)

    # measurement noise on the sensor: isotropic, so the RMS of the 3-D error / angle is as stated
    m = len(tau)
    dp = rng.normal(size=(m, 3)) * cfg.position_noise_mm / np.sqrt(3.0)
    dr = Rotation.from_rotvec(rng.normal(size=(m, 3)) * np.radians(cfg.rotation_noise_deg) / np.sqrt(3.0)).as_matrix()
    T_meas = T_sensor_true.copy()
    T_meas[:, :3, :3] = dr @ T_sensor_true[:, :3, :3]
    T_meas[:, :3, 3] += dp

    # the tracker-to-CT registration as known: off by ct_error_deg about the anatomy, ct_error_mm
    Rd = Rotation.from_rotvec(_random_axis(rng) * np.radians(cfg.ct_error_deg)).as_matrix()
    D = _rigid(Rd, centroid - Rd @ centroid + _random_axis(rng) * cfg.ct_error_mm)
    T_ct_from_tracker_known = D @ T_ct_from_tracker

    from pipeline.nav.tracker_io import write_tracker_csv

    csv = write_tracker_csv(tdir / "poses.csv", cfg.time_offset_s + tau, T_meas, units="mm",
                            comment="endorecon phantom tracker: T_tracker_from_sensor, tracker clock in seconds")
    fmt = lambda T: "\n".join(" ".join(f"{v:.12g}" for v in row) for row in T) + "\n"  # noqa: E731
    write_text(tdir / "hand_eye.txt", "# T_sensor_from_camera (OpenCV camera axes), mm\n" + fmt(T_sensor_from_camera))
    write_text(tdir / "T_ct_from_tracker.txt",
               f"# T_ct_from_tracker (fiducial registration, known to {cfg.ct_error_mm:g} mm / {cfg.ct_error_deg:g} deg), mm\n"
               + fmt(T_ct_from_tracker_known))
    preset = {"tracker": {
        # relative to tracker.yaml: the phantom is written in a temporary folder and renamed
        "poses_file": csv.name,
        "hand_eye_file": "hand_eye.txt",
        "ct_from_tracker_file": "T_ct_from_tracker.txt",
        "units": "mm",
        "match": "timestamp",
        "time_offset_s": cfg.time_offset_s,
        "accuracy_mm": cfg.position_noise_mm,
        "accuracy_deg": cfg.rotation_noise_deg,
        "ct_from_tracker_accuracy_mm": cfg.ct_error_mm,
        "ct_from_tracker_accuracy_deg": cfg.ct_error_deg,
    }}
    write_text(tdir / "tracker.yaml", "# endorecon config for the phantom's tracker (pass with --config)\n"
               + yaml.safe_dump(preset, sort_keys=False))
    write_json(out_dir / "ground_truth" / "tracker.json", {
        "T_ct_from_tracker": T_ct_from_tracker,
        "T_ct_from_tracker_written": T_ct_from_tracker_known,
        "T_sensor_from_camera": T_sensor_from_camera,
        "time_offset_s": cfg.time_offset_s,
        "video_fps": fps,
        "samples": m,
        "config": asdict(cfg),
        "convention": "p_b = T_b_from_a @ p_a; mm; camera axes OpenCV",
    })
    return tdir
