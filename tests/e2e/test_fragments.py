"""Fragments are results: a phantom video whose SfM really splits, reconstructed and registered
fragment by fragment.

The video is the demo's airway phantom (bifurcation, path ending at the carina) with a stretch of
eight frames in the middle as an endoscope records them when the lens is smeared with mucus or
blood: heavily blurred and dark. The frames stage keeps them (the sharpness filter is relative),
SfM cannot register them and the track breaks into two models. Nothing downstream is faked: the
fragments are what pycolmap made of the frames, and the registration of each is judged against
the phantom's true camera centres.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

FRAMES = 40
SMEARED = range(16, 24)
"""Frames blurred (sigma 12 px) and darkened to 30 %: the scope's lens smeared for a moment."""


@pytest.fixture(scope="module")
def split_run(tmp_path_factory) -> tuple[Path, Path]:
    """(phantom folder, run folder) of frames -> sfm -> dense -> ct -> register -> report."""
    from pipeline import phantom
    from pipeline.config import load_config
    from pipeline.demo import DEMO_PRESET
    from pipeline.orchestrate import Inputs, run_pipeline

    root = tmp_path_factory.mktemp("fragments")
    preset = json.loads(json.dumps(DEMO_PRESET))
    preset["phantom"]["endoscope"].update(frames=FRAMES, width=240, height=192)
    preset["phantom"].update(write_ct=False, write_video=False)  # the CT stage reads the phantom's mesh
    preset["dense"] = {"preset": "fast"}
    cfg = load_config(base=preset)
    ph = root / "ph"
    phantom.run(cfg.phantom, out_dir=ph)
    src = root / "video"
    shutil.copytree(ph / "frames", src)
    for p in sorted(src.glob("*.png"))[SMEARED.start:SMEARED.stop]:
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), (cv2.GaussianBlur(img, (0, 0), 12) * 0.3).astype(np.uint8))
    run = root / "run"
    run_pipeline(cfg, Inputs(source=src, intrinsics=ph / "intrinsics.yaml", mask=ph / "mask.png",
                             ct=[ph / "ct_mesh.ply"]), run)
    return ph, run


def _read(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def test_sfm_splits_and_dense_reconstructs_every_fragment(split_run):
    from pipeline.report.ply import read_ply

    _, run = split_run
    sfm = _read(run / "sfm" / "sfm.json")
    frags = sfm["fragments"]
    assert len(frags) == 2, sfm["model_sizes"]
    smeared = {f"{i:05d}" for i in SMEARED}
    before = {f"{i:05d}" for i in range(SMEARED.start)}
    after = {f"{i:05d}" for i in range(SMEARED.stop, FRAMES)}
    got = sorted((set(f["frames"]) for f in frags), key=min)
    # each side of the smear is one fragment (a frame or two at its edge may be lost), none of the smeared
    assert got[0] <= before and len(got[0]) >= len(before) - 2
    assert got[1] <= after and len(got[1]) >= len(after) - 2
    assert not smeared & (got[0] | got[1])
    dense = _read(run / "dense" / "dense.json")
    listed = dense["fragments"]
    assert [f["id"] for f in listed] == [0, 1] and all(f["status"] == "ok" for f in listed)
    assert listed[0]["path"] == "." and listed[1]["path"] == "fragments/1"
    for f, s in zip(listed, frags, strict=True):
        d = run / "dense" / f["path"]
        cloud = read_ply(d / "cloud.ply")
        assert len(cloud.vertices) == f["num_points"] > 5000
        assert f["num_views"] == f["frames"] == s["registered"]
        # its own depth maps, one per frame of the fragment
        assert {p.name.split(".")[0] for p in (d / "depth_maps").glob("*.geometric.bin")} == set(s["frames"])
        assert f["accepted_fraction_median"] > 0.2


def test_each_fragment_registered_on_its_own_and_judged_against_truth(split_run):
    from pipeline.phantom import load_ground_truth
    from pipeline.geometry import apply, umeyama
    from pipeline.report.ply import read_ply
    from pipeline.report.stage import load_cameras

    ph, run = split_run
    reg = _read(run / "register" / "register.json")
    entries = reg["fragments"]
    assert [e["id"] for e in entries] == [0, 1]
    gt = load_ground_truth(ph)
    true = {Path(n).stem: c for n, c in zip(gt.names, gt.camera_centres_mm, strict=True)}
    ok = []
    for e in entries:
        assert e["status"] in ("registered", "failed")
        C, names = load_cameras(run / "sfm" / e["path"] / "cameras.json")
        err = np.linalg.norm(apply(np.asarray(e["T_ct_from_cloud"]), C) - [true[n] for n in names], axis=1)
        if e["success"]:
            ok.append(e["id"])
            # a fragment that says it registered is where the truth says, at its own scale (that of
            # the similarity between its SfM camera centres and the true ones)
            assert np.sqrt(np.mean(err**2)) < 0.5, (e["id"], err)
            true_scale = np.cbrt(np.linalg.det(umeyama(C, np.array([true[n] for n in names]), with_scale=True)[:3, :3]))
            assert e["scale"] == pytest.approx(true_scale, rel=0.03) and e["rms_mm"] < 0.5
        else:
            assert e["failure_reason"], e  # never a silent failure
        if e["path"] != ".":
            sub = _read(run / "register" / e["path"] / "registration.json")
            assert sub["success"] == e["success"] and sub["fragment"] == e["id"]
    # the fragment that ends looking at the carina is observable; the other only slides down a tube
    assert ok, entries
    # the placement of time-neighbouring fragments is judged only between registered ones
    assert isinstance(reg["placement"], list) and len(reg["placement"]) == max(0, len(ok) - 1)
    # the merged cloud holds exactly the fragments that registered, in CT mm
    merged = read_ply(Path(reg["merged_cloud"]))
    ids = merged.scalars["fragment"]
    assert sorted(set(ids.astype(int).tolist())) == ok
    for fid in ok:
        path = "." if fid == 0 else f"fragments/{fid}"
        n = len(read_ply(run / "dense" / path / "cloud.ply").vertices)
        assert int((ids == fid).sum()) == n


def test_report_lists_and_colours_the_fragments(split_run):
    _, run = split_run
    metrics = _read(run / "report" / "metrics.json")
    rows = metrics["fragments"]
    reg = _read(run / "register" / "register.json")
    assert [r["id"] for r in rows] == [0, 1]
    for r, e in zip(rows, reg["fragments"], strict=True):
        assert r["frames"] == e["frames"] and r["points"] == e["points"] and r["success"] == e["success"]
        assert r["scale"] == pytest.approx(e["scale"])
        assert ("cloud_to_ct" in r) == e["success"]
        if e["success"]:
            assert r["cloud_to_ct"]["median_mm"] < 0.3
    n_ok = sum(e["success"] for e in reg["fragments"])
    assert metrics["fragments_registered"] == f"{n_ok} of 2"
    assert metrics["merged"]["fragments"] == [e["id"] for e in reg["fragments"] if e["success"]]
    assert 0 < metrics["merged"]["coverage_percent"] <= 100
    page = (run / "report" / "report.html").read_text(encoding="utf-8")
    assert "SfM fragments" in page
    from pipeline.report.stage import fragment_colour

    for e in reg["fragments"]:
        trace = f'"name":"fragment {e["id"]}: {e["frames"]} frames'
        # a registered fragment is drawn in its own colour; a failed one is listed, not drawn
        assert (trace in page) == e["success"]
        if e["success"]:
            assert fragment_colour(e["id"]) in page
        else:
            assert e["failure_reason"][:40] in page.replace("&#x27;", "'")


def test_no_ct_report_shows_each_fragment_with_its_dense_depth(split_run, tmp_path):
    from pipeline.report.config import ReportConfig
    from pipeline.report import run as report
    from pipeline.report.reconstruction import RunDirs

    _, run = split_run
    res = report(ReportConfig(png_views=1), out_dir=tmp_path / "report", cloud=run / "dense" / "cloud.ply",
                 cameras=run / "sfm" / "cameras.json", run_dirs=RunDirs(run / "frames", run / "sfm", run / "dense"))
    frags = _read(res.metrics_json)["reconstruction"]["fragments"]
    assert [f["id"] for f in frags] == [0, 1]
    for f in frags:
        assert f["accepted_depth_fraction_median"] > 0.2 and f["dense_points"] > 5000
        assert (tmp_path / "report" / f"fragment{f['id']}_depth_strip.png").is_file()
