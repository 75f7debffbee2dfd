#!/usr/bin/env python
"""Benchmark of the closest-point engine against its peers, all in one process on the same points.

Meshes: a bent tube (airway-like, radius 9 mm), the real CT airway (pharynx+larynx+trachea,
cm -> mm), the Stanford bunny (m -> mm) and a size sweep of tubes. Queries: points within 1 mm of
the surface and points spread over the bounding box. Engines: the five strategies of
``pipeline.spatial``, Open3D ``RaycastingScene.compute_closest_points`` (same thread count),
``trimesh.proximity.closest_point`` (on a subsample) and, for the point-cloud mode, SciPy
``cKDTree``. Modes: cold, and warm (re-query after a 0.1 mm / 0.5 deg motion of all queries, with
the first answer's faces as hints; peers without hints simply re-query).

Prints a table and one JSON line per case (prefixed ``JSON ``). ``--quick`` runs small sizes.

    .venv/bin/python scripts/bench_closest_point.py --quick
    .venv/bin/python scripts/bench_closest_point.py            # full run (minutes)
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

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.spatial import STRATEGIES, CovarianceTree  # noqa: E402
from pipeline.spatial.meshes import bent_tube, load_upper_airway_mm  # noqa: E402
from tests.fixtures.meshes import load_bunny  # noqa: E402  (test data, not in the package)

DATA = REPO / ".." / "shared" / "data"
SLOW = {"LinearSearch", "BoundingSphereSearch"}  # O(F) per query: run on a subsample


TIMES: dict[int, tuple[float, float]] = {}


def timed(fn, repeats: int):
    """Wall time of `repeats` calls after one warm-up; returns (best seconds, last result).

    The best (not the median) is used because the benchmark machine is shared: other
    processes only ever add time. The median is kept too (see `last_median`).
    """
    out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    timed.last_median = float(np.median(times))
    return float(np.min(times)), out


def near_queries(rng, v, f, n, within_mm=1.0):
    fi = rng.integers(0, f.shape[0], n)
    w = rng.dirichlet([1, 1, 1], n)
    on = np.einsum("nk,nkd->nd", w, v[f[fi]])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return on + d * rng.uniform(0, within_mm, (n, 1))


def box_queries(rng, v, n):
    return rng.uniform(v.min(0), v.max(0), (n, 3))


def small_motion(points, centre, *, shift_mm=0.1, angle_deg=0.5, seed=1):
    """Rotate all points by angle_deg about a random axis through centre, then shift by shift_mm."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    t = rng.normal(size=3)
    t *= shift_mm / np.linalg.norm(t)
    return (points - centre) @ R.T + centre + t


class Open3DPeer:
    def __init__(self, v, f, threads):
        from pipeline._o3d import o3d

        self.o3d, self.threads = o3d, threads
        self.v32, self.f32 = o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32))

    def build(self):
        o3d = self.o3d
        scene = o3d.t.geometry.RaycastingScene(nthreads=self.threads)
        scene.add_triangles(self.v32, self.f32)
        # the BVH is committed lazily by the first query: include it in the build
        scene.compute_closest_points(o3d.core.Tensor(np.zeros((1, 3), np.float32)), nthreads=self.threads)
        self.scene = scene
        return scene

    def query(self, q32):
        return self.scene.compute_closest_points(q32, nthreads=self.threads)


def versions():
    out = {"python": platform.python_version(), "numpy": np.__version__, "cpu_count": os.cpu_count()}
    try:
        from pipeline._o3d import o3d

        out["open3d"] = o3d.__version__
    except Exception:  # pragma: no cover - optional peer
        pass
    try:
        import scipy
        import trimesh

        out["scipy"], out["trimesh"] = scipy.__version__, trimesh.__version__
    except Exception:  # pragma: no cover
        pass
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    except Exception:  # pragma: no cover
        pass
    return out


def emit(rows, row):
    rows.append(row)
    print("JSON " + json.dumps(row), flush=True)


def bench_mesh(name, v, f, args, rows, rng, *, strategies, peers=True):
    threads = args.threads
    v = v - v.mean(0)  # centred: fair to Open3D's float32 (speed is unaffected)
    n = args.queries
    qsets = {"near1mm": near_queries(rng, v, f, n), "bbox": box_queries(rng, v, n)}
    centre = v.mean(0)
    o3d_peer = Open3DPeer(v, f, threads) if peers else None
    o3d_build = None
    if o3d_peer is not None:
        o3d_build, _ = timed(o3d_peer.build, args.repeats)
    trees = {}
    for sname in strategies:
        cls = STRATEGIES[sname]
        bt, tree = timed(lambda: cls(v, f, threads=threads), 1 if sname in SLOW else args.repeats)
        trees[sname] = (tree, bt)
    for qname, q in qsets.items():
        moved = small_motion(q, centre)
        base = {"mesh": name, "n_faces": int(f.shape[0]), "queries": qname, "threads": threads}
        o3d_qps = {}
        if o3d_peer is not None:
            o3d = o3d_peer.o3d
            q32, m32 = o3d.core.Tensor(q.astype(np.float32)), o3d.core.Tensor(moved.astype(np.float32))
            for mode, qq in (("cold", q32), ("warm", m32)):
                t, _ = timed(lambda: o3d_peer.query(qq), args.repeats)
                o3d_qps[mode] = n / t
                emit(rows, {**base, "engine": "Open3D", "mode": mode, "n_queries": n, "queries_per_s": n / t,
                            "queries_per_s_median": n / timed.last_median, "build_s": o3d_build,
                            "bytes_per_triangle": None})
        for sname, (tree, bt) in trees.items():
            qq, mm = (q, moved)
            if sname in SLOW:
                qq, mm = q[: args.slow_queries], moved[: args.slow_queries]
            reps = 1 if sname in SLOW else args.repeats
            tc, cold = timed(lambda: tree.closest_points(qq, threads=threads), reps)
            mc = timed.last_median
            tw, _ = timed(lambda: tree.closest_points(mm, hint_faces=cold.faces, threads=threads), reps)
            mw = timed.last_median
            for mode, t, med in (("cold", tc, mc), ("warm", tw, mw)):
                qps = len(qq) / t
                row = {**base, "engine": sname, "mode": mode, "n_queries": len(qq), "queries_per_s": qps,
                       "queries_per_s_median": len(qq) / med, "build_s": bt,
                       "bytes_per_triangle": tree.nbytes / f.shape[0], "depth": tree.depth}
                if o3d_qps:
                    row["ratio_qps_vs_open3d"] = qps / o3d_qps[mode]
                    row["ratio_build_vs_open3d"] = bt / o3d_build
                emit(rows, row)
        if peers and args.trimesh_queries > 0:
            import trimesh

            mesh = trimesh.Trimesh(v, f, process=False)
            sub = q[: args.trimesh_queries]
            t0 = time.perf_counter()
            trimesh.proximity.closest_point(mesh, sub)
            t = time.perf_counter() - t0
            row = {**base, "engine": "trimesh", "mode": "cold", "n_queries": len(sub), "queries_per_s": len(sub) / t,
                   "build_s": None, "bytes_per_triangle": None}
            if o3d_qps:
                row["ratio_qps_vs_open3d"] = row["queries_per_s"] / o3d_qps["cold"]
            emit(rows, row)


def bench_cloud(name, v, args, rows, rng):
    """Point-cloud mode: CovarianceTree.from_points vs cKDTree on the mesh vertices."""
    from scipy.spatial import cKDTree

    threads = args.threads
    v = v - v.mean(0)
    n = args.queries
    q = v[rng.integers(0, len(v), n)] + rng.normal(size=(n, 3)) * 0.5
    base = {"mesh": name + "-vertices", "n_faces": int(len(v)), "queries": "near0.5mm", "threads": threads}
    bt_ck, ck = timed(lambda: cKDTree(v), args.repeats)
    t_ck, (d_ck, _) = timed(lambda: ck.query(q, workers=threads), args.repeats)
    emit(rows, {**base, "engine": "scipy.cKDTree", "mode": "cold", "n_queries": n, "queries_per_s": n / t_ck,
                "build_s": bt_ck, "bytes_per_triangle": None})
    for sname in ("KDTree", "CovarianceTree"):
        cls = STRATEGIES[sname]
        bt, tree = timed(lambda: cls.from_points(v, threads=threads), args.repeats)
        t, res = timed(lambda: tree.closest_points(q, threads=threads), args.repeats)
        assert np.allclose(res.distances, d_ck, rtol=1e-9, atol=1e-12)
        emit(rows, {**base, "engine": sname + ".from_points", "mode": "cold", "n_queries": n, "queries_per_s": n / t,
                    "build_s": bt, "bytes_per_triangle": tree.nbytes / len(v),
                    "ratio_qps_vs_ckdtree": (n / t) / (n / t_ck), "ratio_build_vs_ckdtree": bt / bt_ck})


def sweep(args, rows, rng):
    """Per-query cost of the CovarianceTree (and Open3D) over tube sizes."""
    saved = args.repeats, args.trimesh_queries
    args.repeats, args.trimesh_queries = args.sweep_repeats, 0
    names = []
    for nt in args.sweep:
        v, f = bent_tube(nt)
        names.append(f"sweep-{nt // 1000}k")
        bench_mesh(names[-1], v, f, args, rows, rng, strategies=["CovarianceTree"], peers=not args.no_peers_in_sweep)
    args.repeats, args.trimesh_queries = saved
    # per-query cost growth against log F
    for qname in ("near1mm", "bbox"):
        pts = [(r["n_faces"], 1.0 / r["queries_per_s"]) for r in rows
               if r["engine"] == "CovarianceTree" and r["mode"] == "cold" and r["queries"] == qname and r["mesh"] in names]
        if len(pts) >= 2:
            (f0, c0), (f1, c1) = pts[0], pts[-1]
            emit(rows, {"mesh": "sweep", "n_faces": f1, "queries": qname, "engine": "CovarianceTree", "mode": "cold",
                        "threads": args.threads, "queries_per_s": 1.0 / c1, "build_s": None, "bytes_per_triangle": None,
                        "cost_ratio": c1 / c0, "log_f_ratio": np.log(f1) / np.log(f0), "f_ratio": f1 / f0})


def print_table(rows):
    print()
    hdr = f"{'mesh':<20}{'F':>9} {'queries':<10}{'engine':<28}{'mode':<5}{'kq/s':>9}{'build s':>9}{'B/tri':>7}{'x peer':>7}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if r["mesh"] == "sweep":
            print(f"sweep {r['queries']}: per-query cost x{r['cost_ratio']:.2f} for F x{r['f_ratio']:.0f} (log F x{r['log_f_ratio']:.2f})")
            continue
        bpt = r.get("bytes_per_triangle")
        ratio = r.get("ratio_qps_vs_open3d", r.get("ratio_qps_vs_ckdtree"))
        print(
            f"{r['mesh']:<20}{r['n_faces']:>9} {r['queries']:<10}{r['engine']:<28}{r['mode']:<5}"
            f"{r['queries_per_s'] / 1e3:>9.1f}{(r['build_s'] if r['build_s'] is not None else float('nan')):>9.3f}"
            f"{(bpt if bpt is not None else float('nan')):>7.0f}{(ratio if ratio is not None else float('nan')):>7.2f}"
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small sizes (tube 50k, 20k queries, sweep to 160k)")
    p.add_argument("--threads", type=int, default=os.cpu_count(), help="threads for every engine (default: all cores)")
    p.add_argument("--queries", type=int, default=None, help="queries per set (default 100k, quick 20k)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats after a warm-up (median; default 3, quick 1)")
    p.add_argument("--only", choices=["tube", "airway", "bunny", "sweep", "cloud"], nargs="*", default=None)
    p.add_argument("--sweep-repeats", type=int, default=1, help="timed repeats in the size sweep")
    p.add_argument("--no-peers-in-sweep", action="store_true", help="skip Open3D in the size sweep")
    args = p.parse_args(argv)
    args.queries = args.queries or (20_000 if args.quick else 100_000)
    args.repeats = args.repeats or (1 if args.quick else 3)
    args.slow_queries = 200 if args.quick else 500
    args.trimesh_queries = 500 if args.quick else 2000
    args.sweep = [10_000, 40_000, 160_000] if args.quick else [10_000, 40_000, 160_000, 640_000, 2_560_000, 4_000_000]
    only = set(args.only or ["tube", "airway", "bunny", "sweep", "cloud"])
    info = versions()
    print("JSON " + json.dumps({"versions": info, "threads": args.threads, "queries": args.queries, "quick": args.quick}))
    rng = np.random.default_rng(0)
    rows: list[dict] = []
    all5 = list(STRATEGIES)
    if "tube" in only:
        v, f = bent_tube(50_000 if args.quick else 200_000)
        bench_mesh(f"tube-{f.shape[0] // 1000}k", v, f, args, rows, rng, strategies=all5)
    if "airway" in only and (DATA / "upper-airway-pd01").is_dir():
        v, f = load_upper_airway_mm(DATA)
        bench_mesh("airway-ct", v, f, args, rows, rng, strategies=all5)
    if "bunny" in only and (DATA / "bunny").is_dir():
        v, f = load_bunny(DATA)
        bench_mesh("bunny-mm", v * 1000.0, f, args, rows, rng, strategies=all5)
    if "cloud" in only and (DATA / "upper-airway-pd01").is_dir():
        v, f = load_upper_airway_mm(DATA)
        bench_cloud("airway-ct", v, args, rows, rng)
    if "sweep" in only:
        sweep(args, rows, rng)
    print_table(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
