#!/usr/bin/env python
"""Per-call cost of the closest-point core's threads: the persistent pool against new threads
per call (the behaviour before the pool), in one process on the same tree and points.

Both peers run the same query code through ``Index.query(..., pool=True/False)`` (the C++
binding, below the Python validation, which is the same for both); they differ only in where
the helper threads come from. Calls alternate between the peers (the order flips every round)
so that the load of a shared machine hits both alike. The work is split into chunks of 1024
queries whatever the thread count, so a batch of at most 1024 points runs on the calling thread
alone in both peers (no helper is asked for): those rows are the control.

Meshes: a bent tube (airway-like, radius 9 mm) of 50,000 triangles, queries within 1 mm of the
surface (as in the registration's refinement); and the same tube with 200 triangles, where a
query costs little and the per-call thread cost stands out. Prints a table and one JSON line per case (prefixed ``JSON ``);
``--out PREFIX`` also writes PREFIX.json (the JSON lines) and PREFIX.md (the table).

    OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/bench_thread_pool.py --out benchmarks/thread_pool
"""

from __future__ import annotations

import argparse
import datetime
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

from pipeline.spatial import CovarianceTree, _core  # noqa: E402
from pipeline.spatial.meshes import bent_tube  # noqa: E402
from bench_closest_point import near_queries  # noqa: E402  (the same query points as the closest-point benchmark)

PEERS = ("spawn", "pool")  # new threads per call (before) / the persistent pool (now)


def time_peers(tree, q, threads, rounds):
    """Per-call wall and process-CPU seconds of each peer over `rounds` alternating calls (after
    one warm-up call each). Returns {peer: (wall array, cpu array)}; checks the answers agree."""
    core = tree._core
    ref = {p: core.query(q, None, np.inf, threads, pool=(p == "pool")) for p in PEERS}
    for a, b in zip(ref["spawn"], ref["pool"]):
        if a.tobytes() != b.tobytes():
            raise AssertionError("the peers' answers differ")
    wall = {p: np.empty(rounds) for p in PEERS}
    cpu = {p: np.empty(rounds) for p in PEERS}
    for r in range(rounds):
        for p in PEERS if r % 2 == 0 else PEERS[::-1]:
            pool = p == "pool"
            c0, t0 = time.process_time(), time.perf_counter()
            core.query(q, None, np.inf, threads, pool=pool)
            wall[p][r] = time.perf_counter() - t0
            cpu[p][r] = time.process_time() - c0
    return {p: (wall[p], cpu[p]) for p in PEERS}


def meta():
    out = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpu_count": os.cpu_count(),
        "load_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
    }
    try:
        out["commit"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
    except OSError:  # pragma: no cover
        pass
    return out


def table(rows, info):
    lines = [
        "| mesh (triangles) | batch (points) | threads | helpers asked | new threads per call: median wall | pool: median wall | "
        "ratio (wall) | saved per call | CPU per call: new threads / pool |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['faces']:,} | {r['n']:,} | {r['threads']} | {r['helpers']} | {r['spawn_wall_median_us']:,.1f} µs | "
            f"{r['pool_wall_median_us']:,.1f} µs | {r['ratio_wall_median']:.2f}× | "
            f"{r['spawn_wall_median_us'] - r['pool_wall_median_us']:,.1f} µs | "
            f"{r['spawn_cpu_mean_us']:,.1f} / {r['pool_cpu_mean_us']:,.1f} µs |"
        )
    head = (
        "CovarianceTree over a bent tube, queries within 1 mm of the surface; "
        f"commit {info.get('commit')}, Python {info['python']}, {info['cpu_count']} CPUs, "
        f"load {info['load_1min']:.1f} at the start, {info['utc']}. Ratio: new-threads time / pool time "
        "(> 1: the pool is faster). Medians over the rounds; CPU: process CPU time per call, mean."
    )
    return head + "\n\n" + "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 2000, 5000, 10000, 100000])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--faces", type=int, nargs="+", default=[50000, 200], help="triangles of the tubes")
    ap.add_argument("--budget-s", type=float, default=1.0, help="rough wall seconds per (size, threads) case")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="write OUT.json and OUT.md")
    args = ap.parse_args(argv)

    info = meta()
    lines = [json.dumps({"bench": "thread_pool", "meta": info, "args": {
        "faces": args.faces, "sizes": args.sizes, "threads": args.threads, "budget_s": args.budget_s,
        "seed": args.seed}})]
    print("JSON " + lines[0], flush=True)
    rows = []
    for n_faces, n in ((nf, n) for nf in args.faces for n in args.sizes):
        rng = np.random.default_rng(args.seed)
        v, f = bent_tube(n_faces)
        tree = CovarianceTree(v, f)
        q = near_queries(rng, v, f, n)
        t0 = time.perf_counter()
        tree._core.query(q, None, np.inf, 1)
        one = max(time.perf_counter() - t0, 1e-6)
        rounds = int(np.clip(args.budget_s / (2 * one), 15, 3000))
        for threads in args.threads:
            res = time_peers(tree, q, threads, rounds)
            row = {"bench": "thread_pool", "faces": int(f.shape[0]), "n": n, "threads": threads, "rounds": rounds,
                   "helpers": max(0, min(threads, -(-n // 1024)) - 1)}
            for p in PEERS:
                wall, cpu = res[p]
                row[f"{p}_wall_median_us"] = float(np.median(wall) * 1e6)
                row[f"{p}_wall_best_us"] = float(np.min(wall) * 1e6)
                row[f"{p}_wall_p90_us"] = float(np.percentile(wall, 90) * 1e6)
                row[f"{p}_cpu_mean_us"] = float(np.mean(cpu) * 1e6)
            row["ratio_wall_median"] = row["spawn_wall_median_us"] / row["pool_wall_median_us"]
            row["ratio_wall_best"] = row["spawn_wall_best_us"] / row["pool_wall_best_us"]
            row["pool_workers"] = int(_core.pool_workers())
            rows.append(row)
            line = json.dumps(row)
            lines.append(line)
            print(
                f"faces={f.shape[0]:>6} n={n:>7} threads={threads}: new threads {row['spawn_wall_median_us']:10.1f} us  "
                f"pool {row['pool_wall_median_us']:10.1f} us  ratio {row['ratio_wall_median']:.2f}x "
                f"(best {row['ratio_wall_best']:.2f}x)",
                flush=True,
            )
            print("JSON " + line, flush=True)
    md = table(rows, info)
    print(md)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text("\n".join(lines) + "\n")
        cmd = "OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/bench_thread_pool.py " + " ".join(
            sys.argv[1:] if argv is None else argv)
        args.out.with_suffix(".md").write_text(
            "# Threads of the closest-point core: persistent pool vs new threads per call\n\n"
            f"Command: `{cmd}`\n\n" + md
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
