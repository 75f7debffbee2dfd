"""The dense stage reconstructs every SfM fragment, each into its own folder, and reports one
that fails without failing the stage.

The fragments are two halves of a true camera path through the phantom (a COLMAP model in CT mm,
see :mod:`tests.dense.colmap_workspace`), so each fragment's cloud is judged against the truth
without any alignment.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.dense import DenseConfig, run
from tests.dense.colmap_workspace import make_workspace, split_model


@pytest.fixture(scope="module")
def split_sfm(small_phantom_run, tmp_path_factory):
    """An sfm folder with two fragments (keyframes 1-12 and 13-20 of the true path)."""

    from pipeline.io_utils import write_json

    root = small_phantom_run
    ws = make_workspace(root / "ph", root / "frames", tmp_path_factory.mktemp("ws") / "ws", depth_maps=False)
    sfm = tmp_path_factory.mktemp("split") / "sfm"
    frags = [{"id": k, "path": f"fragments/{k}", "registered": small.num_reg_images(),
              "frames": sorted(small.image(i).name.rsplit(".", 1)[0] for i in small.reg_image_ids())}
             for k, small in enumerate(split_model(ws, sfm, (range(1, 13), range(13, 21))))]
    write_json(sfm / "sfm.json", {"fragments": frags})
    return root, sfm, frags


def test_every_fragment_reconstructed_in_its_own_folder(split_sfm, tmp_path):
    from pipeline.dense.evaluate import cloud_accuracy
    from pipeline.phantom import load_ground_truth
    from pipeline.report.ply import read_ply

    root, sfm, frags = split_sfm
    out = tmp_path / "dense"
    res = run(DenseConfig(preset="fast"), frames_dir=root / "frames", sfm_dir=sfm, out_dir=out)
    info = json.loads(res.summary_path.read_text(encoding="utf-8"))
    listed = info["fragments"]
    assert [(f["id"], f["path"], f["status"]) for f in listed] == [(0, ".", "ok"), (1, "fragments/1", "ok")]
    gt = load_ground_truth(root / "ph")
    for f, s in zip(listed, frags, strict=True):
        d = out / f["path"]
        sub = json.loads((d / "dense.json").read_text(encoding="utf-8"))
        assert f["frames"] == f["num_views"] == sub["num_views"] == s["registered"]
        assert {v["name"] for v in sub["views"]} == set(s["frames"])
        assert {p.name.split(".")[0] for p in (d / "depth_maps").glob("*.geometric.bin")} == set(s["frames"])
        xyz = read_ply(d / "cloud.ply").vertices
        assert len(xyz) == f["num_points"] == sub["num_points"] > 2000
        # the model is in CT mm: each fragment's cloud lies on the true wall
        acc = cloud_accuracy(xyz, gt)
        assert acc["median_distance_mm"] < 0.15, (f["id"], acc)
    # fragment 1 is its own reconstruction, not a copy of the main one
    a, b = (read_ply(out / p / "cloud.ply").vertices for p in (".", "fragments/1"))
    assert abs(np.median(a[:, 2]) - np.median(b[:, 2])) > 1.0
    # fragments off: the largest model only, as before
    off = run(DenseConfig(preset="fast", fragments=False), frames_dir=root / "frames", sfm_dir=sfm,
              out_dir=tmp_path / "off")
    assert [f["id"] for f in json.loads(off.summary_path.read_text(encoding="utf-8"))["fragments"]] == [0]
    assert not (tmp_path / "off" / "fragments").exists()


def test_a_fragment_without_dense_depth_is_listed_with_its_reason(split_sfm, tmp_path):
    import pycolmap

    root, sfm, frags = split_sfm
    bad = tmp_path / "sfm"
    shutil.copytree(sfm, bad)
    # fragment 1 keeps its poses but no sparse point: no view gets a depth range
    rec = pycolmap.Reconstruction(str(bad / "fragments" / "1" / "model"))
    for pid in list(rec.point3D_ids()):
        rec.delete_point3D(pid)
    rec.write_binary(str(bad / "fragments" / "1" / "model"))
    res = run(DenseConfig(preset="fast"), frames_dir=root / "frames", sfm_dir=bad, out_dir=tmp_path / "dense")
    listed = json.loads(res.summary_path.read_text(encoding="utf-8"))["fragments"]
    assert listed[0]["status"] == "ok" and res.num_points == listed[0]["num_points"] > 2000
    assert listed[1]["status"] == "failed" and "every depth map is empty" in listed[1]["reason"]
    assert listed[1]["frames"] == frags[1]["registered"]
    # the no-CT report says so for that fragment
    from pipeline.report.reconstruction import RunDirs, fragments

    fr = fragments(RunDirs(None, bad, tmp_path / "dense"))
    assert fr[0].dense_failure is None and fr[0].summary()["dense_points"] == listed[0]["num_points"]
    assert fr[1].dense_dir is None and "every depth map is empty" in fr[1].summary()["dense_failure"]
