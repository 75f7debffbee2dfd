"""A tracker prior for every SfM fragment: each fragment (its own SfM frame and scale) gets its own
tracker fit and prior, the registration of each starts from its prior, and a fragment whose
tracker poses are garbage is not trusted and searches automatically.

The run folder is what the sfm and dense stages write when the track breaks into three models: the
phantom airway's true camera path, every keyframe registered in one of three fragments, each
fragment's cameras and dense cloud in its own random similarity frame. The clouds are ray-cast
from the fragment's true cameras into the CT mesh (the first wall each ray meets), with noise and
outliers. The tracker is the phantom's (0.5 mm / 0.5 deg noise, its own 40 Hz clock, a hand-eye
offset, ``T_ct_from_tracker`` off by 2 mm / 3 deg); over the third fragment's stretch its samples
are shuffled in time. The oracle is the true camera path.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import apply, invert, make_similarity, random_rotation
from pipeline.io_utils import write_json
from tests.nav.conftest import FPS, write_run

FRAMES = 60
FRAGMENTS = {0: range(0, 24), 1: range(28, 44), 2: range(48, 60)}
"""Keyframes of each SfM fragment (source indices); the frames between are lost where the track broke."""
SHUFFLED = 2
"""The fragment whose tracker samples are shuffled in time."""


def _airway_and_path(seed: int):
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.render import camera_path

    cfg = PhantomConfig(seed=seed)
    cfg.airway.target_triangles = 4000
    cfg.path.length_mm = 30.0
    airway = make_airway(cfg.airway, seed)
    return airway, camera_path(airway, cfg.path, FRAMES, seed)


def _ray_cast_cloud(maker, T_ct_from_camera: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """CT points (mm) an endoscope sees from these poses: the first wall hit by rays in a 90 deg
    cone about each optical axis (OpenCV +z), 0.05 mm noise and 5 % uniform outliers."""
    n = 400
    i = np.arange(n) + 0.5
    cos_t = 1 - (1 - np.cos(np.radians(45))) * i / n  # uniform over the spherical cap
    phi = np.pi * (1 + 5**0.5) * i
    sin_t = np.sqrt(1 - cos_t**2)
    local = np.stack([np.cos(phi) * sin_t, np.sin(phi) * sin_t, cos_t], axis=1)
    pts = []
    for T in T_ct_from_camera[::2]:
        d = local @ T[:3, :3].T
        t = maker.cast(np.repeat(T[None, :3, 3], n, 0), d)
        ok = np.isfinite(t) & (t < 40.0)
        pts.append(T[:3, 3] + d[ok] * t[ok, None])
    P = np.concatenate(pts)
    P = P + rng.normal(scale=0.05, size=P.shape)
    lo, hi = P.min(axis=0), P.max(axis=0)
    out = rng.uniform(lo, hi, size=(len(P) // 19, 3))
    return np.concatenate([P, out])


@pytest.fixture(scope="module")
def fragmented_run(tmp_path_factory):
    """(run folder, tracker folder, true poses, {fragment: T_cloud_from_ct})."""
    from pipeline.ct.mesh_io import save_mesh_ply
    from pipeline.nav.tracker_io import read_tracker_csv, write_tracker_csv
    from pipeline.phantom.tracker import write_tracker
    from pipeline.report.ply import write_ply
    from tests.fixtures.endoscope_views import ViewMaker

    root = tmp_path_factory.mktemp("fragment_priors")
    seed = 0
    airway, T = _airway_and_path(seed)
    tdir = write_tracker(root / "phantom", T, FPS, seed)
    # over the third fragment's stretch the tracker's samples are shuffled: garbage poses
    trk = read_tracker_csv(tdir / "poses.csv")
    t_from = 1234.5 + (FRAGMENTS[SHUFFLED].start - 1) / FPS
    idx = np.flatnonzero(trk.keys >= t_from)
    poses = trk.T_tracker_from_sensor.copy()
    # (samples of the whole recording in random order: poses from anywhere along the path)
    poses[idx] = poses[np.random.default_rng(1).choice(len(poses), size=len(idx), replace=False)]
    write_tracker_csv(tdir / "poses.csv", trk.keys, poses, units="mm", comment="phantom tracker, one stretch shuffled")

    run = root / "run"
    rng = np.random.default_rng(7)
    maker = ViewMaker(airway.vertices_mm, airway.faces)
    frames = [{"name": f"{i:05d}", "source_index": i} for i in range(FRAMES)]
    sims, listed, dense = {}, [], []
    for k, keys in FRAGMENTS.items():
        keys = np.asarray(keys)
        sims[k] = invert(make_similarity(rng.uniform(2.0, 20.0), random_rotation(rng), rng.normal(size=3) * 30))
        sub = "." if k == 0 else f"fragments/{k}"
        write_run(root / f"frag{k}", T, keys, sims[k])
        cams = (root / f"frag{k}" / "sfm" / "cameras.json").read_text(encoding="utf-8")
        for d in {run / "sfm" / sub, run / "sfm" / "fragments" / str(k)}:
            d.mkdir(parents=True, exist_ok=True)
            (d / "cameras.json").write_text(cams, encoding="utf-8")
        listed.append({"id": k, "path": f"fragments/{k}", "frames": [f"{i:05d}" for i in keys], "registered": len(keys)})
        cloud = apply(sims[k], _ray_cast_cloud(maker, T[keys], rng))
        (run / "dense" / sub).mkdir(parents=True, exist_ok=True)
        write_ply(run / "dense" / sub / "cloud.ply", cloud, colors=np.full((len(cloud), 3), 180, np.uint8))
        dense.append({"id": k, "path": sub, "frames": len(keys), "status": "ok", "num_points": len(cloud)})
    write_json(run / "frames" / "frames.json", {"frames": frames})
    write_json(run / "sfm" / "sfm.json", {"fragments": listed})
    write_json(run / "dense" / "dense.json", {"fragments": dense})
    save_mesh_ply(run / "ct" / "ct_mesh.ply", airway.vertices_mm, airway.faces)
    return run, tdir, T, sims


def _tracker(run: Path, tdir: Path):
    from pipeline.nav import stage
    from pipeline.nav.config import TrackerConfig

    cfg = TrackerConfig(time_offset_s=1234.5, accuracy_mm=0.5, accuracy_deg=0.5, frame_rate_hz=FPS)
    return stage.run(cfg, frames_dir=run / "frames", sfm_dir=run / "sfm", poses=tdir / "poses.csv",
                     hand_eye=tdir / "hand_eye.txt", ct_from_tracker=tdir / "T_ct_from_tracker.txt", out_dir=run / "tracker")


def _centre_errors(T_ct_from_cloud, T_cloud_from_ct, T_true, keys) -> np.ndarray:
    """Distances (mm) of the fragment's camera centres mapped by ``T_ct_from_cloud`` from the truth."""
    true = T_true[np.asarray(keys), :3, 3]
    return np.linalg.norm(apply(np.asarray(T_ct_from_cloud), apply(T_cloud_from_ct, true)) - true, axis=1)


def test_each_fragment_gets_its_own_prior_and_registers_from_it(fragmented_run):
    from pipeline.config import Config
    from pipeline.orchestrate import Inputs, _register
    from pipeline.runfolder import RunFolder

    run, tdir, T, sims = fragmented_run
    res = _tracker(run, tdir)
    summary = json.loads(res.summary_path.read_text(encoding="utf-8"))
    assert res.trusted and res.prior_path is not None
    frags = {e["id"]: e for e in summary["fragments"]}
    assert sorted(frags) == [1, 2]
    # fragment 1: its own fit (its own scale), trusted, its own prior near the truth
    assert frags[1]["trusted"], frags[1]["problems"]
    assert frags[1]["keyframes_matched"] == len(FRAGMENTS[1])
    assert set(res.fragment_priors) == {1}
    prior1 = json.loads(res.fragment_priors[1].read_text(encoding="utf-8"))
    # a 16-keyframe stretch of 0.5 mm noise fixes the scale less well than the whole path: the
    # prior's scale tolerance must hold the truth
    true_scale = 1.0 / float(np.cbrt(np.linalg.det(sims[1][:3, :3])))
    ratio = frags[1]["scale_mm_per_unit"] / true_scale
    print(f"fragment 1 scale / truth {ratio:.4f} (std {frags[1]['scale_std_rel']:.4f}, "
          f"tolerance x{prior1['tolerance']['scale_ratio']:.3f})")
    assert abs(np.log(ratio)) < np.log(prior1["tolerance"]["scale_ratio"])
    assert res.fragment_priors[1] == run / "tracker" / "fragments" / "1" / "prior.json"
    errs = {0: _centre_errors(json.loads(res.prior_path.read_text())["T_ct_from_cloud"], sims[0], T, FRAGMENTS[0]),
            1: _centre_errors(prior1["T_ct_from_cloud"], sims[1], T, FRAGMENTS[1])}
    print("prior camera-centre errors (mm): " + ", ".join(
        f"fragment {k} RMS {np.sqrt(np.mean(e**2)):.2f} max {e.max():.2f}" for k, e in errs.items()))
    for k, e in errs.items():
        # T_ct_from_tracker is 2 mm / 3 deg off about the path's centroid: a few mm at the cameras
        assert np.sqrt(np.mean(e**2)) < 4.0 and e.max() < 5.0, (k, e)
    assert prior1["tolerance"]["translation_mm"] >= errs[1].max()
    # fragment 2's tracker samples are shuffled: not trusted, no prior, the reason stated
    assert not frags[SHUFFLED]["trusted"] and frags[SHUFFLED]["problems"]
    assert not (run / "tracker" / "fragments" / str(SHUFFLED) / "prior.json").exists()
    assert frags[SHUFFLED]["prior"]["used"] is False

    # the registration: fragment 0 from tracker/prior.json, fragment 1 from its own prior, 2 automatic
    reg = _register(Config(), Inputs(tracker=tdir / "poses.csv", ct=[run / "ct" / "ct_mesh.ply"]), RunFolder(run),
                    run / "register")
    entries = {e["id"]: e for e in reg.fragments}
    assert entries[1]["init"] == "tracker prior" and entries[SHUFFLED]["init"] == "automatic"
    sub = json.loads((run / "register" / "fragments" / "1" / "registration.json").read_text(encoding="utf-8"))
    assert sub["init"] == "tracker prior" and sub["prior"] == str(res.fragment_priors[1])
    e1 = _centre_errors(entries[1]["T_ct_from_cloud"], sims[1], T, FRAGMENTS[1])
    e0 = _centre_errors(reg.T_ct_from_cloud, sims[0], T, FRAGMENTS[0])
    print(f"registered camera-centre errors (mm): fragment 0 RMS {np.sqrt(np.mean(e0**2)):.3f} ({reg.success}), "
          f"fragment 1 RMS {np.sqrt(np.mean(e1**2)):.3f} ({entries[1]['success']}: {entries[1]['failure_reason']}), "
          f"fragment 2 ({entries[2]['success']}: {entries[2]['failure_reason']})")
    # within the prior's tolerance of the truth, and where the truth is. (The verdict is the
    # assessment's: on this smooth phantom tube it may flag the pose weakly observable, which
    # does not move it; the fragment's search must have stayed within its prior.)
    assert e1.max() <= prior1["tolerance"]["translation_mm"]
    assert np.sqrt(np.mean(e1**2)) < 0.5
    assert entries[1]["search"] == "cameras+prior" and entries[SHUFFLED]["search"] == "cameras"


def test_without_fragments_nothing_changes(fragmented_run, tmp_path):
    """A single-model run: no ``fragments`` in tracker.json, no fragment folders."""
    import shutil

    run, tdir, _, _ = fragmented_run
    single = tmp_path / "run"
    shutil.copytree(run / "frames", single / "frames")
    shutil.copytree(run / "sfm", single / "sfm", ignore=shutil.ignore_patterns("fragments", "sfm.json"))
    res = _tracker(single, tdir)
    summary = json.loads(res.summary_path.read_text(encoding="utf-8"))
    assert "fragments" not in summary and res.fragment_priors == {}
    assert not (single / "tracker" / "fragments").exists()
