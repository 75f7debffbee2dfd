#!/usr/bin/env python
"""Benchmark of the registration on endoscope views (issue 14), peers in the same run.

Views come from ``tests/fixtures/endoscope_views.py``: the surface seen from a camera path
inside the lumen (4 stops 3 mm apart, 100 deg cone, depth <= 40 mm), 0.1 mm noise, a smooth
0.3 mm deformation along the normals, 15 % outliers, a random similarity (scale 0.1-10, any
rotation). Targets: ``airway`` (real PD01 pharynx + larynx + trachea), ``nasal`` (PD01 vest +
olf + resp2, open and incomplete), ``phantom`` (the procedural airway of pipeline.phantom),
``nasal_phantom`` (the closed procedural nasal cavity of pipeline.phantom.nasal, seed 0).

Methods on the same views:
* ``auto``: ``register_points`` with the camera centres (automatic);
* ``prior``: the same with a prior drawn within 15 mm, 30 deg, x2 of the truth;
* ``bare``: no camera centres (optional, ``--bare``);
* ``o3d_fpfh``: Open3D FPFH + RANSAC + point-to-plane ICP, given the true scale;
* ``o3d_icp``: Open3D similarity point-to-point ICP from the centroid (scale from RMS radii).
TEASER++ is not run: ``cmeel-teaser-plusplus`` has no wheel here and its source build downloads
googletest from GitHub, which this machine cannot reach.

Error = RMS over the view's true surface points of |T_est x - T_true x| (and at the camera
centres); success = error <= 0.5 mm. A false success is ``success=True`` with error > 0.5 mm.

    OMP_NUM_THREADS=2 python scripts/bench_register.py --views 100 --targets airway --seed 10 --no-peers \
        --json benchmarks/register_airway100.json

Prints a table and one JSON line (versions, commit, settings, per-bin results, per-view rows).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the view generator lives in tests/fixtures (not in the package)

OK_MM = 0.5


def _mesh(name: str):
    from pipeline.spatial.meshes import load_upper_airway_mm

    data = REPO / ".." / "shared" / "data"
    if name == "airway":
        return load_upper_airway_mm(data)
    if name == "nasal":
        return load_upper_airway_mm(data, ("vest", "olf", "resp2"))
    if name == "nasal_phantom":
        from pipeline.phantom.config import NasalConfig
        from pipeline.phantom.nasal import make_nasal_cavity

        a = make_nasal_cavity(NasalConfig(), 0)
        return a.vertices_mm, a.faces
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import AirwayConfig

    a = make_airway(AirwayConfig(), 0)
    return a.vertices_mm, a.faces


def _prior(view, rng):
    from pipeline.register import solvers as sv
    from tests.fixtures.endoscope_views import random_rotation

    T = view.T_ct_from_cloud
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / s
    ax = random_rotation(rng)[:, 0]
    dR = sv.rodrigues(ax * np.deg2rad(rng.uniform(0, 30)))
    f = float(np.exp(rng.uniform(-np.log(2), np.log(2))))
    c = view.cameras_cloud.mean(axis=0)
    u = rng.normal(size=3)
    x = sv.apply(T, c[None])[0] + u / np.linalg.norm(u) * rng.uniform(0, 15)
    Rp = dR @ R
    Tp = sv.make_similarity(s * f, Rp, x - s * f * Rp @ c)
    return Tp


def _o3d_fpfh(view, s_true):
    from pipeline._o3d import o3d

    V = view._V
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(view.points * (1.0 / s_true)))
    tgt = view._o3d_target
    vox = 1.0
    s_d = src.voxel_down_sample(vox)
    for pc in (s_d,):
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * vox, max_nn=30))
    f_s = o3d.pipelines.registration.compute_fpfh_feature(s_d, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * vox, max_nn=100))
    res = o3d.pipelines.registration.registration_ransac_based_on_feature_matching(
        s_d, view._o3d_target_down, f_s, view._o3d_target_fpfh, True, 1.5 * vox,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(False), 3,
        [o3d.pipelines.registration.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         o3d.pipelines.registration.CorrespondenceCheckerBasedOnDistance(1.5 * vox)],
        o3d.pipelines.registration.RANSACConvergenceCriteria(100000, 0.999))
    icp = o3d.pipelines.registration.registration_icp(
        src, tgt, 1.0, res.transformation, o3d.pipelines.registration.TransformationEstimationPointToPlane())
    S = np.diag([1 / s_true, 1 / s_true, 1 / s_true, 1.0])
    return np.asarray(icp.transformation) @ S


def _o3d_icp(view):
    from pipeline._o3d import o3d

    P = view.points
    c = P.mean(axis=0)
    tgt_pts = np.asarray(view._o3d_target.points)
    r_c = np.sqrt(np.mean(np.sum((P - c) ** 2, axis=1)))
    # the view's centroid is unknown to a peer without cameras: start at the CT mesh's centroid
    ct_c = tgt_pts.mean(axis=0)
    r_t = 20.0  # a typical view radius (mm); the peer needs some scale
    T0 = np.eye(4)
    T0[:3, :3] *= r_t / r_c
    T0[:3, 3] = ct_c - (r_t / r_c) * c
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    icp = o3d.pipelines.registration.registration_icp(
        src, view._o3d_target, 5.0, T0, o3d.pipelines.registration.TransformationEstimationPointToPoint(True),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100))
    return np.asarray(icp.transformation)


def _bins(rows, method):
    out = {}
    keys = [("<300", lambda r: r["area_bin"] == "<300"), ("300-1000", lambda r: r["area_bin"] == "300-1000"),
            (">1000", lambda r: r["area_bin"] == ">1000"), ("observable", lambda r: r["observable"]),
            ("unobservable", lambda r: not r["observable"]), ("all", lambda r: True)]
    for name, sel in keys:
        rs = [r[method] for r in rows if sel(r) and method in r]
        if not rs:
            continue
        out[name] = {
            "n": len(rs),
            "within_0.5mm": float(np.mean([x["err_mm"] <= OK_MM for x in rs])),
            "success_flag_and_within": float(np.mean([x["success"] and x["err_mm"] <= OK_MM for x in rs])),
            "false_success": int(sum(x["success"] and x["err_mm"] > OK_MM for x in rs)),
            "median_s": float(np.median([x["time_s"] for x in rs])),
            "max_s": float(np.max([x["time_s"] for x in rs])),
        }
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, default=10, help="views per target")
    p.add_argument("--targets", nargs="+", default=["airway", "nasal"], choices=["airway", "nasal", "phantom", "nasal_phantom"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-prior", action="store_true")
    p.add_argument("--bare", action="store_true", help="also run without camera centres")
    p.add_argument("--no-auto", action="store_true", help="skip the automatic registration with cameras (e.g. a bare-only run)")
    p.add_argument("--no-peers", action="store_true")
    p.add_argument("--deform-mm", type=float, default=0.3,
                   help="peak smooth deformation of the views (mm; 0.3 = the issue's views, 0 = none)")
    p.add_argument("--peer-views", type=int, default=None,
                   help="run the (slow) peers on the first N views of each target only (default: all)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="registration config override (repeatable), e.g. lumen_min_camera_fraction=0.75")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    from pipeline._o3d import o3d
    from pipeline.register.api import register_points
    from pipeline.register.config import RegisterConfig
    from pipeline.register.freespace import FreeSpace
    from pipeline.register.matching import Target
    from pipeline.register.search import Prior
    from tests.fixtures.endoscope_views import PD01_AIR_SIDE, PHANTOM_AIR_SIDE, ViewMaker, registration_errors_mm

    from pipeline.config import load_config

    cfg = load_config(None, [f"register.threads={args.threads}"]
                      + [o if o.startswith("register.") else f"register.{o}" for o in args.set]).register
    results, all_rows = {}, []
    try:  # the code measured is the checkout's at the start (it may move on during a long run)
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    for name in args.targets:
        V, F = _mesh(name)
        t0 = time.perf_counter()
        target = Target.from_mesh(V, F)
        space = FreeSpace(V, F)
        space.lumen_table(target.tree, n=cfg.search_cube_cells, max_positions=cfg.search_positions)
        t_prep = time.perf_counter() - t0
        maker = ViewMaker(V, F, air_side=PD01_AIR_SIDE if name in ("airway", "nasal") else PHANTOM_AIR_SIDE)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
        tgt = mesh.sample_points_uniformly(200_000)
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0, max_nn=30))
        tgt_d = tgt.voxel_down_sample(1.0)
        tgt_d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0, max_nn=30))
        tgt_f = o3d.pipelines.registration.compute_fpfh_feature(tgt_d, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0, max_nn=100))
        rng = np.random.default_rng(args.seed)
        rows = []
        for i in range(args.views):
            v = maker.make(rng, deform_mm=args.deform_mm)
            v._V, v._o3d_target, v._o3d_target_down, v._o3d_target_fpfh = V, tgt, tgt_d, tgt_f
            s_true = float(np.cbrt(np.linalg.det(v.T_cloud_from_ct[:3, :3])))
            row = {"target": name, "view": i, "area_mm2": v.area_mm2, "area_bin": v.area_bin, "eig_ratio": v.eig_ratio,
                   "observable": v.observable, "n_points": int(len(v.points))}

            def run(key, fn):
                t = time.perf_counter()
                out = fn()
                dt = time.perf_counter() - t
                if isinstance(out, np.ndarray):
                    T, succ, conf, why, tim = out, False, 0.0, "", {}
                else:
                    T, succ, conf, why, tim = out.T_ct_from_cloud, out.success, out.confidence, out.failure_reason, out.timings
                e, ec = registration_errors_mm(T, v)
                row[key] = {"err_mm": e, "cam_err_mm": ec, "success": bool(succ), "confidence": conf, "time_s": dt,
                            "failure_reason": why, "timings": {k: round(x, 3) for k, x in tim.items()}}
                if not isinstance(out, np.ndarray):  # the verdict's terms, for its calibration
                    row[key].update(predicted_error_mm=out.predicted_error_mm, eig_ratio_found=out.eig_ratio, margin=out.margin)

            if not args.no_auto:
                run("auto", lambda: register_points(v.points, target.tree, V, F, cfg, target=target, cameras=v.cameras_cloud, space=space))
            # the prior is drawn whether it runs or not: the views that follow stay the same
            pr = Prior(_prior(v, rng), cfg.init_tolerance_mm, cfg.init_tolerance_deg, cfg.init_tolerance_scale)
            if not args.no_prior:
                run("prior", lambda: register_points(v.points, target.tree, V, F, cfg, target=target, cameras=v.cameras_cloud,
                                                     space=space, prior=pr))
            if args.bare:
                run("bare", lambda: register_points(v.points, target.tree, V, F, cfg, target=target))
            if not args.no_peers and (args.peer_views is None or i < args.peer_views):
                run("o3d_fpfh", lambda: _o3d_fpfh(v, s_true))
                run("o3d_icp", lambda: _o3d_icp(v))
            rows.append(row)
            if args.json:  # written after every view: an interrupted run keeps what it measured
                args.json.write_text(json.dumps({"partial": True, "rows": all_rows + rows}, indent=1), encoding="utf-8")
            parts = [f"{name} {i:3d} area {v.area_mm2:6.0f} eig {v.eig_ratio:.4f} obs {int(v.observable)}"]
            for m in ("auto", "prior", "bare"):
                if m in row:
                    parts.append(f"{m} err {row[m]['err_mm']:7.2f} succ {int(row[m]['success'])} {row[m]['time_s']:5.1f}s")
            if "o3d_fpfh" in row:
                parts.append(f"fpfh {row['o3d_fpfh']['err_mm']:7.2f} icp {row['o3d_icp']['err_mm']:7.2f}")
            first = next((row[m] for m in ("auto", "prior", "bare") if m in row), None)
            if first is not None and not first["success"] and first["failure_reason"]:
                parts.append(first["failure_reason"][:90])
            print(" | ".join(parts), flush=True)
        methods = [m for m in ("auto", "prior", "bare", "o3d_fpfh", "o3d_icp") if any(m in r for r in rows)]
        results[name] = {"prep_s": t_prep, "views": len(rows), **{m: _bins(rows, m) for m in methods}}
        # where the time goes: median wall seconds per step (search scoring, rays, verify, refine, fine, assess)
        results[name]["profile_median_s"] = {
            m: {k: float(np.median([r[m]["timings"].get(k, 0.0) for r in rows if m in r]))
                for k in sorted({k for r in rows if m in r for k in r[m]["timings"]})}
            for m in ("auto", "prior", "bare") if m in methods}
        all_rows += rows
    # calibration: success rate (within 0.5 mm) per confidence bin of the flagged successes
    calib = {}
    for m in ("auto", "prior", "bare"):
        xs = [r[m] for r in all_rows if m in r and r[m]["success"]]
        for lo, hi in ((0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)):
            b = [x for x in xs if lo <= x["confidence"] < hi]
            if b:
                calib[f"{m} {lo:.2f}-{min(hi, 1):.2f}"] = {"n": len(b), "within_0.5mm": float(np.mean([x["err_mm"] <= OK_MM for x in b]))}
    out = {"bench": "register_views", "commit": commit, "python": platform.python_version(), "numpy": np.__version__,
           "open3d": o3d.__version__, "threads": args.threads, "views_per_target": args.views, "seed": args.seed, "overrides": args.set, "deform_mm": args.deform_mm,
           "peer_views": args.peer_views, "load_average": list(__import__("os").getloadavg()),
           "teaser": "not run: cmeel-teaser-plusplus has no wheel for this platform and its source build downloads googletest from GitHub, which this machine cannot reach",
           "results": results, "confidence_calibration": calib}
    print(json.dumps(out))
    if args.json:
        args.json.write_text(json.dumps({**out, "rows": all_rows}, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
