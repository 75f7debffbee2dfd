"""The tracker stage against the phantom's ground truth: metric scale, prior accuracy, refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.geometry import apply, decompose_similarity, rotation_angle_deg
from pipeline.nav import stage
from pipeline.nav.config import TrackerConfig
from tests.nav.conftest import make_tracked


def _cfg(**kw) -> TrackerConfig:
    cfg = TrackerConfig(time_offset_s=1234.5, accuracy_mm=0.5, accuracy_deg=0.5)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def _run(tp, cfg=None, *, out="tracker", ct=True, hand_eye=True):
    ph = tp.phantom_dir / "tracker"
    return stage.run(cfg or _cfg(), frames_dir=tp.run_dir / "frames", sfm_dir=tp.run_dir / "sfm",
                     poses=ph / "poses.csv", hand_eye=ph / "hand_eye.txt" if hand_eye else None,
                     ct_from_tracker=ph / "T_ct_from_tracker.txt" if ct else None, out_dir=tp.run_dir / out)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_metric_scale_within_one_percent_of_truth(tmp_path, seed):
    """Phantom tracker with 0.5 mm / 0.5 deg RMS noise, its own clock and rate, a hand-eye offset."""
    tp = make_tracked(tmp_path, seed=seed)
    res = _run(tp, _cfg(frame_rate_hz=25.0))
    summary = json.loads(res.summary_path.read_text())
    assert res.trusted, summary["problems"]
    assert abs(res.scale_mm_per_unit / tp.true_scale_mm_per_unit - 1) < 0.01
    assert summary["keyframes_matched"] == len(tp.keyframes)
    assert 0.2 < res.rms_mm < 0.8


def test_prior_is_as_good_as_the_stated_ct_registration(tmp_path):
    tp = make_tracked(tmp_path, seed=5)
    res = _run(tp, _cfg(frame_rate_hz=25.0))
    prior = json.loads(res.prior_path.read_text())
    T_prior = np.asarray(prior["T_ct_from_cloud"])
    T_true = np.linalg.inv(tp.T_cloud_from_ct)
    centres_cloud = apply(tp.T_cloud_from_ct, tp.T_ct_from_camera[tp.keyframes, :3, 3])
    err = np.linalg.norm(apply(T_prior, centres_cloud) - apply(T_true, centres_cloud), axis=1)
    # T_ct_from_tracker is written off by 2 mm and 3 deg about the path's centroid: 2 mm at the
    # centroid, growing with the distance from it (a 30 mm path: < 2 + 15 * sin(3 deg) + noise)
    assert 1.0 < float(np.sqrt(np.mean(err**2))) < 3.5
    s_p, R_p, _ = decompose_similarity(T_prior)
    s_t, R_t, _ = decompose_similarity(T_true)
    assert abs(rotation_angle_deg(R_p.T @ R_t) - 3.0) < 0.5
    tol = prior["tolerance"]
    assert tol["translation_mm"] >= float(err.max()) and tol["rotation_deg"] >= 3.0 and tol["scale_ratio"] >= s_p / s_t
    # without the hand-eye transform the cameras are placed 12 mm off: the tracker is not trusted
    res_bad = _run(tp, _cfg(frame_rate_hz=25.0), out="tracker_no_hand_eye", hand_eye=False)
    bad = json.loads(res_bad.summary_path.read_text())
    assert not res_bad.trusted and bad["problems"] and res_bad.prior_path is None
    assert bad["prior"]["used"] is False


def test_wrong_clock_offset_is_an_error_naming_the_file(tmp_path):
    tp = make_tracked(tmp_path, seed=0, frames=30)
    with pytest.raises(InputError) as exc:
        _run(tp, _cfg(frame_rate_hz=25.0, time_offset_s=0.0))
    msg = str(exc.value)
    assert "poses.csv" in msg and "do not overlap" in msg and "tracker.time_offset_s" in msg and "\n" not in msg
    # half a second off: most frames are still covered and are interpolated at the wrong time
    res = _run(tp, _cfg(frame_rate_hz=25.0, time_offset_s=1234.5 + 0.3, min_matched_fraction=0.5), out="late")
    late = json.loads(res.summary_path.read_text())
    assert late["keyframes_matched"] < len(tp.keyframes) and all("outside" in v for v in late["unmatched"].values())


def test_another_recording_is_not_trusted(tmp_path):
    """A tracker file of another path (the wrong patient or session) disagrees with the images."""
    tp = make_tracked(tmp_path / "a", seed=0)
    other = make_tracked(tmp_path / "b", seed=2)
    res = stage.run(_cfg(frame_rate_hz=25.0), frames_dir=tp.run_dir / "frames", sfm_dir=tp.run_dir / "sfm",
                    poses=other.phantom_dir / "tracker" / "poses.csv",
                    hand_eye=other.phantom_dir / "tracker" / "hand_eye.txt", out_dir=tmp_path / "out")
    assert not res.trusted


def test_phantom_writes_tracker_files(tmp_path):
    from tests.conftest import make_small_phantom

    ph = make_small_phantom(tmp_path / "ph", seed=0, frames=6, path_length_mm=5.0, size=(64, 48))
    for name in ("poses.csv", "hand_eye.txt", "T_ct_from_tracker.txt", "tracker.yaml"):
        assert (ph / "tracker" / name).is_file()
    truth = json.loads((ph / "ground_truth" / "tracker.json").read_text())
    from pipeline.config import load_config
    from pipeline.nav.tracker_io import read_rigid, read_tracker_csv

    cfg = load_config(ph / "tracker" / "tracker.yaml")
    trk = read_tracker_csv(cfg.tracker.poses_file)
    assert trk.keys[0] == pytest.approx(truth["time_offset_s"]) and trk.keys[-1] == pytest.approx(1234.5 + 5 / 25.0)
    np.testing.assert_allclose(read_rigid(cfg.tracker.hand_eye_file, "hand-eye"), truth["T_sensor_from_camera"], atol=1e-9)
    # the phantom is written in a temporary folder and renamed: tracker.yaml must survive a move
    moved = ph.rename(tmp_path / "moved")
    cfg = load_config(moved / "tracker" / "tracker.yaml")
    for f in (cfg.tracker.poses_file, cfg.tracker.hand_eye_file, cfg.tracker.ct_from_tracker_file):
        assert Path(f).is_file() and Path(f).parent == moved / "tracker"


def test_clock_offset_is_estimated_when_asked(tmp_path):
    """The stated offset is 120 ms late; searching +-0.25 s finds the tracker's true clock."""
    tp = make_tracked(tmp_path, seed=2)
    off = _run(tp, _cfg(frame_rate_hz=25.0, time_offset_s=1234.5 + 0.12, min_matched_fraction=0.3), out="off", ct=False)
    found = _run(tp, _cfg(frame_rate_hz=25.0, time_offset_s=1234.5 + 0.12, time_offset_search_s=0.25), out="found", ct=False)
    a, b = json.loads(off.summary_path.read_text()), json.loads(found.summary_path.read_text())
    assert abs(b["time_offset_s"] - 1234.5) < 0.025
    assert b["rotation_residual_median_deg"] < 0.5 * a["rotation_residual_median_deg"]
    assert found.trusted and abs(found.scale_mm_per_unit / tp.true_scale_mm_per_unit - 1) < 0.01
    assert b["time_offset_search"]["cost"] < b["time_offset_search"]["cost_at_stated"]
