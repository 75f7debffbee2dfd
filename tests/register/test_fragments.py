"""The register stage with several SfM fragments: each on its own (its own frame and scale), the
ones that registered merged in CT mm, the others listed with their reason and kept out."""

from __future__ import annotations

import json

import numpy as np

from pipeline.register import solvers as sv
from pipeline.register.config import RegisterConfig
from pipeline.register.stage import FragmentInput, run

from .conftest import make_problem, max_error_mm


def _cloud(path, P):
    from pipeline.report.ply import write_ply

    return write_ply(path, P, colors=np.full((len(P), 3), 200, np.uint8))


def test_fragments_registered_on_their_own_and_merged(tmp_path, tube_scene):
    from pipeline.ct.mesh_io import save_mesh_ply
    from pipeline.report.ply import read_ply

    mesh = tmp_path / "ct_mesh.ply"
    save_mesh_ply(mesh, tube_scene.tube.vertices, tube_scene.tube.faces)
    a = make_problem(tube_scene.tube, 31, n_points=5000)  # two views of the tube, each with its own
    b = make_problem(tube_scene.tube, 32, n_points=4000)  # random similarity (frame and scale)
    assert abs(np.log(sv.decompose_similarity(a.T_true)[0] / sv.decompose_similarity(b.T_true)[0])) > 0.01
    # a third fragment whose cloud is pure noise in a box: it must fail and stay out of the merge
    rng = np.random.default_rng(0)
    noise = rng.uniform(-1, 1, (3000, 3))
    frags = [FragmentInput(1, _cloud(tmp_path / "b.ply", b.cloud), None, 9),
             FragmentInput(2, _cloud(tmp_path / "noise.ply", noise), None, 7),
             FragmentInput(3, None, None, 6, "dense: [dense] every depth map is empty")]
    res = run(RegisterConfig(), cloud=_cloud(tmp_path / "a.ply", a.cloud), ct_mesh=mesh, out_dir=tmp_path / "out",
              fragments=frags, main_frames=12)
    assert res.success and max_error_mm(res.T_ct_from_cloud, a) < 0.25
    entries = {e["id"]: e for e in res.fragments}
    assert sorted(entries) == [0, 1, 2, 3]
    assert entries[0]["frames"] == 12 and entries[0]["path"] == "."
    assert entries[1]["success"] and max_error_mm(np.asarray(entries[1]["T_ct_from_cloud"]), b) < 0.25
    # each its own scale: that of its own similarity
    for e, p in ((entries[0], a), (entries[1], b)):
        assert abs(e["scale"] / sv.decompose_similarity(p.T_true)[0] - 1) < 0.01
    assert not entries[2]["success"] and entries[2]["status"] == "failed" and entries[2]["failure_reason"]
    assert entries[3]["status"] == "no dense cloud" and "every depth map is empty" in entries[3]["failure_reason"]
    # per-fragment files; the merged cloud holds fragments 0 and 1 only, in CT mm
    sub = json.loads((tmp_path / "out" / "fragments" / "1" / "registration.json").read_text(encoding="utf-8"))
    assert sub["fragment"] == 1 and sub["success"]
    assert (tmp_path / "out" / "fragments" / "2" / "aligned_cloud.ply").is_file()
    assert not (tmp_path / "out" / "fragments" / "3").exists()
    merged = read_ply(res.merged_cloud)
    ids = merged.scalars["fragment"]
    assert sorted(set(ids.astype(int).tolist())) == [0, 1]
    assert (ids == 0).sum() == len(a.cloud) and (ids == 1).sum() == len(b.cloud)
    np.testing.assert_allclose(merged.vertices[ids == 1], sv.apply(np.asarray(entries[1]["T_ct_from_cloud"]), b.cloud),
                               atol=1e-4)
    summary = json.loads((tmp_path / "out" / "register.json").read_text(encoding="utf-8"))
    assert [e["id"] for e in summary["fragments"]] == [0, 1, 2, 3] and summary["merged_cloud"] == str(res.merged_cloud)


def test_placement_check_flags_a_fragment_far_from_where_the_scope_went(tmp_path):
    from pipeline.register.stage import placement_checks

    # a scope path along x at 0.8 mm per keyframe; keyframes 0-9 and 16-25 registered in two fragments
    names = [f"{i:05d}" for i in range(26)]
    true = np.stack([0.8 * np.arange(26), 0.3 * np.sin(np.arange(26)), np.zeros(26)], axis=1)
    entries, cams = [], []
    for fid, ks, scale in ((0, range(10), 0.5), (1, range(16, 26), 2.0)):
        T = np.eye(4)
        T[:3, :3] *= scale
        T[:3, 3] = [1.0, -2.0, 3.0]
        C = sv.apply(sv.invert_similarity(T), true[list(ks)])  # each fragment in its own frame and scale
        path = tmp_path / f"cams{fid}.json"
        path.write_text(json.dumps({"images": [{"name": names[k], "center": c.tolist()} for k, c in zip(ks, C)]}))
        entries.append({"id": fid, "success": True, "T_ct_from_cloud": T.tolist()})
        cams.append((fid, path, None))
    (check,) = placement_checks(entries, cams, names)
    assert check["fragments"] == [0, 1] and check["keyframes_between"] == 6 and check["consistent"]
    step = np.median([np.median(np.linalg.norm(np.diff(true[a:b], axis=0), axis=1)) for a, b in ((0, 10), (16, 26))])
    assert abs(check["expected_gap_mm"] - 7 * step) < 1e-6 and abs(check["gap_mm"] - np.linalg.norm(true[16] - true[9])) < 1e-6
    # fragment 1 placed 25 mm along the tube from where it was: flagged; a failed fragment is not judged
    T = np.asarray(entries[1]["T_ct_from_cloud"])
    T[:3, 3] += [25.0, 0, 0]
    entries[1]["T_ct_from_cloud"] = T.tolist()
    (check,) = placement_checks(entries, cams, names)
    assert not check["consistent"] and check["gap_mm"] > 25
    entries[1]["success"] = False
    assert placement_checks(entries, cams, names) == []
