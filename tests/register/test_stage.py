import argparse
import json

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.register import solvers as sv
from pipeline.register.config import RegisterConfig
from pipeline.register.stage import load_landmarks, load_transform, run

from .conftest import make_problem, max_error_mm


def _write(tmp_path, scene, p):
    from pipeline._o3d import o3d
    from pipeline.ct.mesh_io import save_mesh_ply

    cloud = tmp_path / "cloud.ply"
    o3d.io.write_point_cloud(str(cloud), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.cloud)))
    mesh = tmp_path / "ct_mesh.ply"
    save_mesh_ply(mesh, scene.tube.vertices, scene.tube.faces)
    return cloud, mesh


def test_run_writes_registration(tmp_path, tube_scene):
    p = make_problem(tube_scene.tube, 21, n_points=6000)
    cloud, mesh = _write(tmp_path, tube_scene, p)
    res = run(RegisterConfig(), cloud=cloud, ct_mesh=mesh, out_dir=tmp_path / "out")
    data = json.loads(res.registration.read_text(encoding="utf-8"))
    for key in ("T_ct_from_cloud", "scale", "rms_mm", "inlier_fraction", "iterations", "converged", "reason",
                "success", "confidence", "failure_reason", "history", "timings"):
        assert key in data
    T = np.asarray(data["T_ct_from_cloud"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert abs(np.cbrt(np.linalg.det(T[:3, :3])) - data["scale"]) < 1e-9 * data["scale"]
    assert data["success"] and max_error_mm(T, p) < 0.25
    h = data["history"][0]
    assert {"iteration", "scale", "rms_mm", "inlier_fraction", "delta_rotation_deg", "delta_translation_mm"} <= set(h)
    from pipeline._o3d import o3d

    aligned = np.asarray(o3d.io.read_point_cloud(str(res.aligned_cloud)).points)
    np.testing.assert_allclose(aligned, sv.apply(T, p.cloud), atol=1e-6 * np.abs(aligned).max())
    assert (tmp_path / "out" / "register.json").exists()


def test_run_with_init_file_and_landmarks(tmp_path, tube_scene):
    p = make_problem(tube_scene.tube, 22, n_points=5000)
    cloud, mesh = _write(tmp_path, tube_scene, p)
    T0 = sv.make_similarity(1.02, sv.rodrigues(np.radians([2.0, 0, 1.0])), [0.5, 0, 0]) @ p.T_true
    np.savetxt(tmp_path / "T.txt", T0)
    (tmp_path / "T.json").write_text(json.dumps({"T_ct_from_cloud": T0.tolist()}))
    for init in ("T.txt", "T.json"):
        res = run(RegisterConfig(), cloud=cloud, ct_mesh=mesh, out_dir=tmp_path / f"out_{init}", init=tmp_path / init)
        assert res.success and max_error_mm(res.T_ct_from_cloud, p) < 0.25
        assert json.loads(res.registration.read_text(encoding="utf-8"))["candidates"] == 0
    idx = [0, 500, 1000, 1500]
    rows = np.hstack([p.truth_cloud[idx], p.truth_ct[idx]])
    np.savetxt(tmp_path / "lm.csv", rows, delimiter=",", header="cloud xyz, ct xyz")
    res = run(RegisterConfig(), cloud=cloud, ct_mesh=mesh, out_dir=tmp_path / "lm", landmarks=tmp_path / "lm.csv")
    assert res.success and max_error_mm(res.T_ct_from_cloud, p) < 0.25


def test_bad_files(tmp_path):
    (tmp_path / "T.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="4x4"):
        load_transform(tmp_path / "T.txt")
    np.savetxt(tmp_path / "mirror.txt", np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(InputError, match="not a similarity"):
        load_transform(tmp_path / "mirror.txt")
    (tmp_path / "lm.txt").write_text("1 2 3 4 5 6\n")
    with pytest.raises(InputError, match=">= 3"):
        load_landmarks(tmp_path / "lm.txt")
    with pytest.raises(InputError, match="not found"):
        run(RegisterConfig(), cloud=tmp_path / "none.ply", ct_mesh=tmp_path / "none.ply", out_dir=tmp_path)
    np.save(tmp_path / "few.npy", np.zeros((3, 3)))
    with pytest.raises(InputError, match="at least 10"):
        run(RegisterConfig(), cloud=tmp_path / "few.npy", ct_mesh=tmp_path / "none.ply", out_dir=tmp_path)


def test_cli_module(tmp_path, tube_scene):
    from pipeline.config import Config
    from pipeline.cli import register as cli

    p = make_problem(tube_scene.tube, 23, n_points=4000)
    cloud, mesh = _write(tmp_path, tube_scene, p)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args([str(cloud), "--ct", str(mesh), "--out", str(tmp_path / "o")])
    assert cli.main(args, Config()) == 0
    assert json.loads((tmp_path / "o" / "registration.json").read_text(encoding="utf-8"))["success"]
    assert isinstance(cli.HELP, str) and cli.HELP


def test_the_fit_leaves_out_points_triangulated_under_a_narrow_angle(tmp_path, tube_scene):
    """A dense cloud whose narrow-angle points are bent (their depth errs with the SfM's
    relative poses) registers on its well-triangulated points; every point is still mapped."""
    from pipeline.ct.mesh_io import save_mesh_ply
    from pipeline.io.ply import write_ply

    p = make_problem(tube_scene.tube, 23, n_points=6000, outlier_fraction=0.0)
    rng = np.random.default_rng(3)
    narrow = rng.random(len(p.cloud)) < 0.4
    angle = np.where(narrow, rng.uniform(1.0, 6.0, len(p.cloud)), rng.uniform(8.0, 25.0, len(p.cloud)))
    # the narrow-angle points of one side pushed 0.8 mm off the wall, in cloud units
    T = p.T_true
    x_ct = sv.apply(T, p.cloud)
    c = x_ct.mean(axis=0)
    side = (x_ct - c) @ np.linalg.svd(x_ct - c)[2][1] > 0
    bent = x_ct.copy()
    radial = x_ct - c
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    bent[narrow & side] += 0.8 * radial[narrow & side]
    cloud = write_ply(tmp_path / "cloud.ply", sv.apply(sv.invert_similarity(T), bent), scalars={"tri_angle_deg": angle})
    mesh = tmp_path / "ct_mesh.ply"
    save_mesh_ply(mesh, tube_scene.tube.vertices, tube_scene.tube.faces)
    np.savetxt(tmp_path / "T.txt", T)
    errs = {}
    for a in (0.0, 8.0):
        res = run(RegisterConfig(fit_min_tri_angle_deg=a), cloud=cloud, ct_mesh=mesh, out_dir=tmp_path / f"a{a:g}",
                  init=tmp_path / "T.txt")
        data = json.loads(res.registration.read_text(encoding="utf-8"))
        assert data["n_fit_points"] == (len(p.cloud) if a == 0 else int((~narrow).sum()))
        from pipeline.io.ply import read_ply

        assert len(read_ply(res.aligned_cloud).vertices) == len(p.cloud)
        good = ~narrow
        errs[a] = float(np.sqrt(np.mean(np.sum((sv.apply(res.T_ct_from_cloud, p.truth_cloud[good])
                                                - p.truth_ct[good]) ** 2, axis=1))))
    print(errs)
    assert errs[8.0] < 0.05 and errs[0.0] > 3 * errs[8.0]


def test_fit_selection_keeps_the_whole_cloud_without_angles_or_when_too_few_remain():
    from pipeline.register.stage import fit_selection

    cfg = RegisterConfig(fit_min_tri_angle_deg=8.0, fit_min_fraction=0.2)
    angle = np.r_[np.full(85, 3.0), np.full(15, 10.0)]
    assert fit_selection({}, 100, cfg) is None  # no scalar (a user's PLY, .npy)
    assert fit_selection({"tri_angle_deg": angle}, 100, cfg) is None  # 15 % left < 20 %
    keep = fit_selection({"tri_angle_deg": angle}, 100, RegisterConfig(fit_min_tri_angle_deg=8.0, fit_min_fraction=0.1))
    assert keep is not None and keep.sum() == 15 and keep[-15:].all()
    assert fit_selection({"tri_angle_deg": angle}, 100, RegisterConfig(fit_min_tri_angle_deg=0.0)) is None


def test_camera_centres_from_a_colmap_model_folder(tmp_path):
    """``--cameras sparse/0``: the registered images' projection centres of a COLMAP model (here
    a COLMAP 3.x text model written by hand: centre = -R^T t)."""
    from pipeline.register.stage import load_camera_centres

    rng = np.random.default_rng(0)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 PINHOLE 320 256 100 100 160 128\n")
    (model / "points3D.txt").write_text("")
    lines, centres = [], []
    for k in range(1, 6):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        t = rng.normal(size=3)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        centres.append(-R.T @ t)
        lines += [f"{k} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} 1 {k:05d}.png", ""]
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    np.testing.assert_allclose(load_camera_centres(model), np.array(centres), atol=1e-9)
    np.testing.assert_allclose(load_camera_centres(tmp_path), np.array(centres), atol=1e-9)  # the workspace
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no model found"):
        load_camera_centres(tmp_path / "empty")
