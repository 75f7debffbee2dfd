"""``endorecon run --colmap DIR``: a COLMAP workspace in place of the frames and sfm stages.

The workspace is made from a phantom's truth (see ``tests/dense/colmap_workspace.py``): true
path, ray-cast depth maps with noise and 3 % gross outliers, so the fused cloud is in CT mm and
is compared with the true surface directly.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.cli import main
from tests.dense.colmap_workspace import make_workspace, split_model


@pytest.fixture(scope="module")
def workspace(small_phantom_run, tmp_path_factory):
    root = small_phantom_run
    return make_workspace(root / "ph", root / "frames", tmp_path_factory.mktemp("colmap_ws") / "ws")


def _cloud_vs_truth(run_dir, phantom_dir):
    from pipeline._o3d import o3d
    from pipeline.dense.evaluate import cloud_accuracy
    from pipeline.phantom import load_ground_truth

    xyz = np.asarray(o3d.io.read_point_cloud(str(run_dir / "dense" / "cloud.ply")).points)
    return cloud_accuracy(xyz, load_ground_truth(phantom_dir))


def test_colmap_io_round_trip_and_bad_file(tmp_path):
    from pipeline.dense.colmap_io import read_colmap_array, write_colmap_array
    from pipeline.errors import InputError

    rng = np.random.default_rng(1)
    for shape in ((7, 11), (5, 3, 3)):
        a = rng.random(shape).astype(np.float32)
        a.flat[0] = 38.0  # the byte '&' (0x26) inside the data must not confuse the header parser
        p = write_colmap_array(tmp_path / "a.bin", a)
        b = read_colmap_array(p)
        assert b.shape == a.shape and np.array_equal(a, b)
    # COLMAP's layout: slice-major, each slice row-major, after 'width&height&channels&'
    raw = (tmp_path / "a.bin").read_bytes()
    assert raw.startswith(b"3&5&3&")
    assert np.frombuffer(raw[6:], "<f4")[1] == a[0, 1, 0]
    (tmp_path / "bad.bin").write_bytes(b"not a map")
    with pytest.raises(InputError, match="bad.bin"):
        read_colmap_array(tmp_path / "bad.bin")
    (tmp_path / "short.bin").write_bytes(b"4&4&1&" + b"\0" * 8)
    with pytest.raises(InputError, match="truncated"):
        read_colmap_array(tmp_path / "short.bin")


def test_run_on_depth_maps_skips_sfm_and_fuses_an_accurate_cloud(workspace, small_phantom_run, tmp_path):
    from pipeline.config import Config
    from pipeline.orchestrate import Inputs, run_pipeline

    out = tmp_path / "run"
    cfg = Config()
    cfg.report.png_views = 1  # one rendering of the cloud is enough here (the report tests cover the rest)
    res = run_pipeline(cfg, Inputs(), out, colmap=workspace)
    assert res.ran == ["sfm", "dense", "report"]  # no frames stage, no SfM: the model is imported
    sfm = json.loads((out / "sfm" / "sfm.json").read_text(encoding="utf-8"))
    assert sfm["source"] == "colmap_workspace" and sfm["registered"] == 20
    dense = json.loads((out / "dense" / "dense.json").read_text(encoding="utf-8"))
    assert dense["backend"] == "colmap_depth_maps_geometric"
    acc = _cloud_vs_truth(out, small_phantom_run / "ph")
    # 0.2 % depth noise at ~5 mm is ~0.01 mm; the 3 % gross outliers (up to +-50 % of the depth)
    # must be rejected by the consistency check, else the p90 would be millimetres
    assert acc["median_distance_mm"] <= 0.03
    assert acc["p90_distance_mm"] <= 0.1
    assert acc["completeness"] >= 0.8
    assert (out / "report" / "report.html").is_file()
    # the no-CT report: each fragment with its reprojection error, tracks and accepted depth;
    # the fused points' confidence as PLY scalars
    from pipeline.report.ply import read_ply

    rec = json.loads((out / "report" / "metrics.json").read_text(encoding="utf-8"))["reconstruction"]
    (frag,) = rec["fragments"]
    assert frag["frames"] == 20 and frag["mean_track_length"] > 2
    assert frag["mean_reprojection_error_px"] < 0.5  # true poses, true points: only the keypoint rounding
    assert 0.5 < frag["accepted_depth_fraction_median"] <= 1
    cloud = read_ply(out / "dense" / "cloud.ply")
    assert cloud.scalars["num_views"].min() >= 3  # own view + min_consistent_views agreeing
    assert 0 < np.median(cloud.scalars["tri_angle_deg"]) < 90
    page = (out / "report" / "report.html").read_text(encoding="utf-8")
    for png, caption in (("fragment0_cameras.png", "camera path coloured by reprojection error"),
                         ("fragment0_depth_strip.png", "frames and their accepted depth maps"),
                         ("cloud_confidence.png", "agreeing depth maps per point")):
        assert (out / "report" / png).stat().st_size > 1000 and caption in page
    # the rerun is skipped: the workspace is an input whose hash is recorded
    again = run_pipeline(cfg, Inputs(), out, colmap=workspace)
    assert again.ran == []


def test_a_distortion_free_simple_radial_camera_is_a_pinhole(workspace, small_phantom_run, tmp_path):
    """SIMPLE_RADIAL is COLMAP's default camera; with k = 0 COLMAP's undistorter copies the images
    and keeps the model, so the dense stage must take it as it is."""
    import pycolmap

    from pipeline.config import Config
    from pipeline.orchestrate import Inputs, run_pipeline

    ws = tmp_path / "ws"
    shutil.copytree(workspace, ws)
    (ws / "fused.ply").unlink(missing_ok=True)
    rec = pycolmap.Reconstruction(str(ws / "sparse" / "0"))
    for cid, cam in list(rec.cameras.items()):
        fx, fy, cx, cy = cam.params
        assert cam.model_name == "PINHOLE" and fx == fy
        rec.cameras[cid] = pycolmap.Camera(model="SIMPLE_RADIAL", width=cam.width, height=cam.height,
                                           params=[fx, cx, cy, 0.0], camera_id=cid)
    rec.write(str(ws / "sparse" / "0"))
    cfg = Config()
    cfg.report.png_views = 1
    out = tmp_path / "run"
    run_pipeline(cfg, Inputs(), out, colmap=ws)
    dense = json.loads((out / "dense" / "dense.json").read_text(encoding="utf-8"))
    assert dense["backend"] == "colmap_depth_maps_geometric"
    assert _cloud_vs_truth(out, small_phantom_run / "ph")["median_distance_mm"] <= 0.03


def test_is_pinhole_camera_by_model_and_distortion():
    import pycolmap

    from pipeline.dense.views import is_pinhole_camera

    def cam(model, params):
        return pycolmap.Camera(model=model, width=320, height=256, params=params)

    assert is_pinhole_camera(cam("PINHOLE", [100, 101, 160, 128]))
    assert is_pinhole_camera(cam("SIMPLE_RADIAL", [100, 160, 128, 0.0]))
    assert not is_pinhole_camera(cam("SIMPLE_RADIAL", [100, 160, 128, 0.01]))
    assert is_pinhole_camera(cam("OPENCV", [100, 101, 160, 128, 0, 0, 0, 0]))
    assert not is_pinhole_camera(cam("OPENCV", [100, 101, 160, 128, 0, 0, 1e-4, 0]))
    assert not is_pinhole_camera(cam("OPENCV_FISHEYE", [100, 101, 160, 128, 0, 0, 0, 0]))  # equidistant, not pinhole


def test_run_on_fused_ply_keeps_the_users_cloud(workspace, small_phantom_run, tmp_path):
    from pipeline._o3d import o3d
    from pipeline.dense.evaluate import seen_surface_points
    from pipeline.phantom import load_ground_truth

    ws = tmp_path / "ws"
    shutil.copytree(workspace, ws)
    shutil.rmtree(ws / "stereo")
    pts = seen_surface_points(load_ground_truth(small_phantom_run / "ph"), voxel_mm=0.05)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(np.full((len(pts), 3), 0.5))
    assert o3d.io.write_point_cloud(str(ws / "fused.ply"), pcd)
    out = tmp_path / "run"
    assert main(["-q", "run", "--colmap", str(ws), "--out", str(out), "--set", "dense.poisson_depth=0"]) == 0
    dense = json.loads((out / "dense" / "dense.json").read_text(encoding="utf-8"))
    assert dense["backend"] == "colmap_fused_ply" and dense["input"].endswith("fused.ply")
    acc = _cloud_vs_truth(out, small_phantom_run / "ph")
    assert acc["num_points"] > 0.3 * len(pts)  # thinned to the working voxel, not emptied
    assert acc["median_distance_mm"] <= 0.02 and acc["completeness"] >= 0.9


def test_run_on_images_only_runs_the_plane_sweep(workspace, small_phantom_run, tmp_path):
    import pycolmap

    ws = tmp_path / "ws"
    shutil.copytree(workspace, ws)
    shutil.rmtree(ws / "stereo")
    # as COLMAP 3.x writes a text model: cameras, images, points3D .txt (no rigs, no frames)
    model = ws / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    for f in model.iterdir():
        f.unlink()
    rec.write_text(str(model))
    for f in ("rigs.txt", "frames.txt"):
        (model / f).unlink(missing_ok=True)
    out = tmp_path / "run"
    # the model folder itself is enough: the images are found beside sparse/
    assert main(["-q", "run", "--colmap", str(ws / "sparse" / "0"), "--out", str(out), "--set", "dense.preset=fast",
                 "--set", "dense.poisson_depth=0"]) == 0
    dense = json.loads((out / "dense" / "dense.json").read_text(encoding="utf-8"))
    assert dense["backend"] == "torch"
    acc = _cloud_vs_truth(out, small_phantom_run / "ph")
    # the fast preset works at half resolution: one working pixel at ~5 mm depth is ~0.1 mm
    assert acc["num_points"] > 5000 and acc["median_distance_mm"] <= 0.2


@pytest.mark.parametrize("layout", ["missing", "empty", "no_model", "unreadable", "model_without_images"])
def test_bad_workspace_is_one_line_naming_the_folder(layout, workspace, tmp_path, capsys):
    ws = tmp_path / "ws"
    if layout == "model_without_images":
        shutil.copytree(workspace / "sparse" / "0", ws)
    elif layout != "missing":
        ws.mkdir()
    if layout == "no_model":
        (ws / "sparse" / "0").mkdir(parents=True)
        (ws / "sparse" / "0" / "cameras.bin").write_bytes(b"")
    if layout == "unreadable":
        (ws / "sparse" / "0").mkdir(parents=True)
        for f in ("cameras.bin", "images.bin", "points3D.bin"):
            (ws / "sparse" / "0" / f).write_bytes(b"\x07garbage")
    rc = main(["run", "--colmap", str(ws), "--out", str(tmp_path / "run")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(ws) in err[0]


def test_run_needs_a_video_or_a_workspace(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--colmap" in err[0]


def test_report_lists_each_fragment(workspace, tmp_path):
    """Two fragments in the sfm layout (``fragments/<k>/model``): each is reported on its own;
    the main dense folder belongs to the largest, another's to ``dense/fragments/<k>``."""

    from pipeline.io_utils import write_json
    from pipeline.report.reconstruction import RunDirs, fragments

    sfm = tmp_path / "sfm"
    split_model(workspace, sfm, (range(1, 13), range(13, 21)))
    write_json(sfm / "sfm.json", {"fragments": [{"id": 0, "path": "fragments/0", "registered": 12},
                                                {"id": 1, "path": "fragments/1", "registered": 8}]})
    dense = tmp_path / "dense"
    (dense / "fragments" / "1").mkdir(parents=True)
    write_json(dense / "dense.json", {"views": [{"name": "00001", "accepted_fraction": 0.5}]})
    write_json(dense / "fragments" / "1" / "dense.json", {"views": [{"name": "00015", "accepted_fraction": 0.25}]})
    frags = fragments(RunDirs(None, sfm, dense))
    assert [len(f.names) for f in frags] == [12, 8]
    assert frags[0].dense_dir == dense and frags[1].dense_dir == dense / "fragments" / "1"
    assert frags[0].accepted == {"00001": 0.5} and frags[1].accepted == {"00015": 0.25}
    assert all(np.all(f.track_lengths >= 2) and np.all(f.reproj_px < 0.5) for f in frags)
