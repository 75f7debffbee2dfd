#!/usr/bin/env python
"""Benchmark of the registration on big stretches (30-60 % of the wall; the endoscope-view
benchmark is scripts/bench_register.py): success rate, failure flag and time under random similarities.

Clouds are what a camera moving along the airway sees: a connected stretch covering 30-60 % of
the wall (ray hits from poses along the path), 0.1 mm noise, 20 % outliers, then a random
similarity (scale log-uniform 0.1..10, uniform rotation, translation up to 50 mm). A trial
succeeds when every ground-truth surface point lands within 0.25 mm of its true position.
Open3D's ``registration_icp`` with scaling runs on the same clouds from two starts (identity;
centroid + RMS-radius scale pre-alignment).

    python scripts/bench_register_stretch.py --trials 100                 # phantom, 100k pts, 300k tris
    python scripts/bench_register_stretch.py --anatomy airway --trials 100  # real upper airway (PD01)

Prints a table and one JSON line (versions, commit, settings, results). Timings are wall-clock
and process CPU seconds with ``--threads`` query threads (default 2); on a shared machine the
wall-clock figures are inflated by other load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--anatomy", choices=["phantom", "airway", "tube"], default="phantom",
                   help="phantom: procedural bifurcating airway (pipeline.phantom); airway: the real "
                        "PD01 pharynx+larynx+trachea; tube: this package's own bent bifurcating tube")
    p.add_argument("--points", type=int, default=100_000)
    p.add_argument("--triangles", type=int, default=300_000, help="mesh size of the procedural anatomies")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--open3d-trials", type=int, default=None,
                   help="run the Open3D baseline on the first N trials only (default: all; 0 = none)")
    p.add_argument("--json", type=Path, default=None, help="also write the results (with per-trial rows) here")
    return p.parse_args()


def main() -> int:
    args = _parse()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))  # Open3D's ICP threads
    sys.path.insert(0, str(REPO))
    import numpy as np

    from pipeline._o3d import o3d
    from pipeline.register import solvers as sv
    from tests.fixtures import registration as syn  # test data, not in the package
    from pipeline.register.api import register_points
    from pipeline.register.config import RegisterConfig
    from pipeline.register.matching import Target
    from pipeline.register.tree import build_tree

    t0 = time.perf_counter()
    if args.anatomy == "phantom":
        from pipeline.phantom.anatomy import make_airway
        from pipeline.phantom.config import AirwayConfig

        a = make_airway(AirwayConfig(bifurcation=True, target_triangles=args.triangles), args.seed)
        tube = syn.Tube(a.vertices_mm, a.faces, a.centerline_mm)
    elif args.anatomy == "tube":
        tube = syn.bent_bifurcating_airway(args.triangles, seed=args.seed)
    else:
        from pipeline.ct.clean import clean_mesh
        from pipeline.ct.mesh_io import load_ct_mesh

        base = REPO / ".." / "shared" / "data" / "upper-airway-pd01"
        parts = [load_ct_mesh(base / f"{n}.stl.gz", "cm") for n in ("pharynx", "larynx", "trachea")]
        V = np.vstack([p[0] for p in parts])
        off = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        F = np.vstack([p[1] + o for p, o in zip(parts, off)])
        V, F, _ = clean_mesh(V, F, name="upper airway")
        tube = syn.Tube(V, F, syn.centreline_of_tube(V))
    t_mesh = time.perf_counter() - t0
    tree = build_tree(tube.vertices, tube.faces)
    target = Target.from_mesh(tube.vertices, tube.faces, tree)
    cfg = RegisterConfig(threads=args.threads)

    # Open3D target: 200k area-uniform samples of the mesh (point-to-point ICP with scaling)
    tgt_pts = Target.from_mesh(tube.vertices, tube.faces, tree, n_samples=200_000, seed=args.seed + 1).samples
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt_pts))
    tgt_centre = tgt_pts.mean(axis=0)
    tgt_rms = float(np.sqrt(np.mean(np.sum((tgt_pts - tgt_centre) ** 2, axis=1))))
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True)
    crit = o3d.pipelines.registration.ICPConvergenceCriteria()  # Open3D's defaults (30 iterations)
    n_o3d = args.trials if args.open3d_trials is None else args.open3d_trials

    rows = []
    for trial in range(args.trials):
        rng = np.random.default_rng(args.seed * 100_000 + trial)
        frac = float(rng.uniform(0.3, 0.6))
        cloud, truth, _ = syn.camera_visible_cloud(tube, area_fraction=frac, n_points=args.points, noise_mm=0.1,
                                                   outlier_fraction=0.2, rng=rng)
        A = syn.random_similarity(rng)
        c = sv.apply(A, cloud)
        truth_cloud = sv.apply(A, truth)

        def err(T):
            return float(np.max(np.linalg.norm(sv.apply(T, truth_cloud) - truth, axis=1)))

        w0, c0 = time.perf_counter(), time.process_time()
        reg = register_points(c, tree, tube.vertices, tube.faces, cfg, target=target)
        row = {
            "trial": trial, "area_fraction": frac, "true_scale": float(np.cbrt(np.linalg.det(sv.invert_similarity(A)[:3, :3]))),
            "ours": {"max_err_mm": err(reg.T_ct_from_cloud), "success_flag": reg.success, "confidence": reg.confidence,
                     "wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0,
                     "fine_s": reg.timings["fine"], "fine_cpu_s": reg.timings["fine_cpu"], "failure_reason": reg.failure_reason, "scale": reg.scale,
                     "rms_mm": reg.rms_mm, "inlier_fraction": reg.inlier_fraction},
        }
        if trial < n_o3d:
            src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c))
            cen = c.mean(axis=0)
            s0 = tgt_rms / float(np.sqrt(np.mean(np.sum((c - cen) ** 2, axis=1))))
            inits = {"identity": np.eye(4), "centroid_scale": sv.make_similarity(s0, np.eye(3), tgt_centre - s0 * cen)}
            for name, T0 in inits.items():
                w0 = time.perf_counter()
                r = o3d.pipelines.registration.registration_icp(src, tgt, 5.0, T0, est, crit)
                T = np.asarray(r.transformation)
                try:
                    e = err(T) if np.linalg.det(T[:3, :3]) > 0 else float("inf")
                except ValueError:
                    e = float("inf")
                row[f"open3d_{name}"] = {"max_err_mm": e, "fitness": float(r.fitness), "wall_s": time.perf_counter() - w0}
        rows.append(row)
        o = row["ours"]
        print(f"trial {trial:3d} frac {frac:.2f} s {row['true_scale']:7.3f}  ours err {o['max_err_mm']:8.3f} mm "
              f"flag {'ok  ' if o['success_flag'] else 'FAIL'} {o['wall_s']:5.2f} s (fine {o['fine_s']:.2f} s)"
              + "".join(f"  o3d-{k[7:]} err {row[k]['max_err_mm']:.3g} fit {row[k]['fitness']:.2f}" for k in row if k.startswith("open3d_")),
              flush=True)

    def summary(key):
        sel = [r for r in rows if key in r]
        e = np.array([r[key]["max_err_mm"] for r in sel])
        wall = np.array([r[key]["wall_s"] for r in sel])
        out = {"trials": len(sel), "success_rate": float(np.mean(e <= 0.25)), "wall_median_s": float(np.median(wall)),
               "wall_p95_s": float(np.percentile(wall, 95)), "wall_max_s": float(wall.max())}
        if key == "ours":
            flag = np.array([r[key]["success_flag"] for r in rows])
            out.update(
                flagged_failures=int(np.sum(~flag & (e > 0.25))), failures=int(np.sum(e > 0.25)),
                unflagged_failures=int(np.sum(flag & (e > 0.25))), false_alarms=int(np.sum(~flag & (e <= 0.25))),
                cpu_median_s=float(np.median([r[key]["cpu_s"] for r in rows])),
                fine_median_s=float(np.median([r[key]["fine_s"] for r in rows])),
                fine_max_s=float(np.max([r[key]["fine_s"] for r in rows])),
                fine_cpu_median_s=float(np.median([r[key]["fine_cpu_s"] for r in rows])),
                fine_cpu_max_s=float(np.max([r[key]["fine_cpu_s"] for r in rows])),
                cpu_max_s=float(np.max([r[key]["cpu_s"] for r in rows])),
            )
        else:
            out["fitness_median"] = float(np.median([r[key]["fitness"] for r in sel]))
            out["fitness_1_but_failed"] = int(sum(r[key]["fitness"] > 0.99 and r[key]["max_err_mm"] > 0.25 for r in sel))
        return out

    keys = ["ours"] + sorted({k for r in rows for k in r if k.startswith("open3d_")})
    results = {k: summary(k) for k in keys}
    print()
    print(f"{args.anatomy}: {len(tube.faces)} triangles, {args.points} points, {args.trials} trials, {args.threads} threads "
          f"(mesh built in {t_mesh:.1f} s)")
    print(f"{'method':34s} {'trials':>6s} {'success':>8s} {'median s':>9s} {'p95 s':>7s} {'max s':>7s}  notes")
    for k in keys:
        r = results[k]
        note = (f"failures {r['failures']}, flagged {r['flagged_failures']}, unflagged {r['unflagged_failures']}, "
                f"false alarms {r['false_alarms']}; fine stage median {r['fine_median_s']:.2f} s max {r['fine_max_s']:.2f} s; "
                f"fine CPU median {r['fine_cpu_median_s']:.2f} s max {r['fine_cpu_max_s']:.2f} s; "
                f"CPU median {r['cpu_median_s']:.2f} s max {r['cpu_max_s']:.2f} s") if k == "ours" else \
            f"fitness median {r['fitness_median']:.2f}; fitness ~1 on a failed result: {r['fitness_1_but_failed']}"
        name = "endorecon (auto init)" if k == "ours" else f"Open3D ICP+scale ({k[7:]})"
        print(f"{name:34s} {r['trials']:6d} {100 * r['success_rate']:7.0f}% {r['wall_median_s']:9.2f} {r['wall_p95_s']:7.2f} {r['wall_max_s']:7.2f}  {note}")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    record = {
        "bench": "register", "anatomy": args.anatomy, "trials": args.trials, "points": args.points,
        "triangles": int(len(tube.faces)), "threads": args.threads, "seed": args.seed, "commit": commit,
        "python": platform.python_version(), "numpy": np.__version__, "open3d": o3d.__version__,
        "cpu_count": os.cpu_count(), "load_avg": os.getloadavg(), "results": results,
    }
    print(json.dumps(record))
    if args.json:
        args.json.write_text(json.dumps({**record, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
