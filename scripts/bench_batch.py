"""Benchmark ``endorecon batch`` against the same cases run one after another with ``endorecon run``.

    nice -n 10 .venv/bin/python scripts/bench_batch.py [--cases 8] [--frames 12] [--size 160x128]
                                                      [--ct none] [--work /tmp/bench_batch]

Peers, measured in this one process, on the same phantom cohort (``endorecon phantom-cohort``),
each into fresh run folders:

- ``sequential``: every case with ``endorecon run`` (2 threads per stage), one after another,
  each its own process (as a user would script it);
- ``batch``: ``endorecon batch --workers 2 --stage-threads 1`` (two worker processes, one stage
  each at a time, one thread per stage);
- ``batch, nothing changed``: the same batch again (every task finds its stage up to date), which
  measures the engine's cost per stage.

Engine overhead per stage = the median time a task spends outside its stage (orchestration on the
worker: lock, fingerprints, run.json) + the median dispatch gap (a task's start minus the end of
the stage it waits for, while a worker is free). Writes ``benchmarks/batch.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
#: stage settings for the small phantoms (the same for both peers)
SETTINGS = ["dense.preset=fast", "dense.poisson_depth=5", "report.png_views=1", "report.png_size_px=300"]


def _cli(args: list[str], env: dict | None = None) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, cwd=REPO)
    return time.perf_counter() - t0, proc


def _thread_sets(threads: int) -> list[str]:
    from pipeline.batch.manifest import thread_overrides

    out = []
    for kv in thread_overrides(threads):
        out += ["--set", kv]
    return out


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()
    except OSError:
        return "?"


def _overheads(cohort_json: Path) -> dict:
    data = json.loads(cohort_json.read_text())
    tasks = data["batch"]["task_timings"]
    by_case: dict[str, list[dict]] = {}
    for t in tasks:
        by_case.setdefault(t["case"], []).append(t)
    inside = [max(0.0, t["task_s"] - t["stage_s"]) for t in tasks if t["status"] in ("ran", "skipped")]
    # dispatch gap: start of a case's next stage minus the end of its previous one, counted only when
    # the other worker was not also busy (otherwise the wait is queueing, not engine overhead)
    gaps = []
    for ts in by_case.values():
        ts.sort(key=lambda t: t["t_start"])
        for prev, nxt in zip(ts, ts[1:]):
            busy = sum(1 for t in tasks if t is not prev and t["t_start"] < nxt["t_start"] - 1e-3 and t["t_end"] > prev["t_end"])
            if busy < data["batch"]["workers"]:
                gaps.append(max(0.0, nxt["t_start"] - prev["t_end"]))
    return {
        "tasks": len(tasks),
        "median_inside_s": statistics.median(inside) if inside else None,
        "max_inside_s": max(inside) if inside else None,
        "median_dispatch_gap_s": statistics.median(gaps) if gaps else None,
        "dispatch_gaps_counted": len(gaps),
        "engine_wall_s": data["batch"]["wall_s"],
        # from the first task's start to the last task's end (without the workers' first imports
        # before their first task, which the engine wall time includes)
        "span_s": max(t["t_end"] for t in tasks) - min(t["t_start"] for t in tasks),
        "workers": data["batch"]["workers"],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=8)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--size", default="160x128")
    p.add_argument("--path-length", type=float, default=6.0)
    p.add_argument("--ct", choices=("none", "mesh", "volume"), default="none")
    p.add_argument("--work", type=Path, default=Path("/tmp/bench_batch"))
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "batch")
    args = p.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    work = args.work
    work.mkdir(parents=True, exist_ok=True)

    from pipeline.batch.phantoms import PhantomCohortOptions, make_phantom_cohort

    t0 = time.perf_counter()
    manifest = make_phantom_cohort(work / "cohort", PhantomCohortOptions(
        cases=args.cases, frames=args.frames, width=w, height=h, path_length_mm=args.path_length, ct=args.ct))
    t_phantoms = time.perf_counter() - t0
    cases = yaml.safe_load(manifest.read_text())["cases"]
    stamp = f"{int(time.time())}"

    load = {"before_sequential": os.getloadavg()[0]}  # the machine is shared: record how busy it was
    # peer 1: one `endorecon run` per case, one after another, 2 threads per stage
    seq_root = work / f"seq-{stamp}"
    seq_times, seq_fail = {}, []
    sets = [a for kv in SETTINGS for a in ("--set", kv)]
    t0 = time.perf_counter()
    for c in cases:
        base = manifest.parent
        cmd = ["run", base / c["video"], "--intrinsics", base / c["intrinsics"], "--mask", base / c["mask"],
               "--ground-truth", base / c["ground_truth"], "--out", seq_root / c["name"], "-q", *sets, *_thread_sets(2)]
        if "ct" in c:
            cmd += ["--ct", base / c["ct"]]
        dt, proc = _cli(cmd, env={"OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"})
        seq_times[c["name"]] = dt
        if proc.returncode not in (0, 3):
            seq_fail.append((c["name"], proc.stderr[-500:]))
    seq_wall = time.perf_counter() - t0

    # peer 2: endorecon batch, 2 workers, one thread per stage
    batch_root = work / f"batch-{stamp}"
    bcmd = ["batch", manifest, "--out", batch_root, "--workers", "2", "--stage-threads", "1", "--no-dashboard", "-q", *sets]
    load["before_batch"] = os.getloadavg()[0]
    batch_wall, bproc = _cli(bcmd)
    load["after_batch"] = os.getloadavg()[0]
    first = _overheads(batch_root / "cohort.json")
    first_rows = json.loads((batch_root / "cohort.json").read_text())["cases"]

    # peer 3: the same batch again, nothing changed
    rerun_wall, rproc = _cli(bcmd)
    rerun = _overheads(batch_root / "cohort.json")
    rerun_info = json.loads((batch_root / "cohort.json").read_text())["batch"]

    seq_stage_s = 0.0  # the sequential runs' time inside stages (without each process's start and imports)
    for c in cases:
        try:
            recs = json.loads((seq_root / c["name"] / "run.json").read_text())["stages"].values()
            seq_stage_s += sum(r.get("seconds") or 0.0 for r in recs)
        except (OSError, ValueError, KeyError):
            pass
    seq_points = {}
    for c in cases:
        try:
            seq_points[c["name"]] = json.loads((seq_root / c["name"] / "dense" / "dense.json").read_text())["num_points"]
        except (OSError, KeyError, ValueError):
            seq_points[c["name"]] = None
    batch_points = {r["case"]: r["dense_points"] for r in first_rows}
    overhead = (first["median_inside_s"] or 0.0) + (first["median_dispatch_gap_s"] or 0.0)
    import dask
    import distributed

    result = {
        "bench": "batch", "commit": _git_commit(), "python": platform.python_version(),
        "dask": dask.__version__, "distributed": distributed.__version__, "cpus": os.cpu_count(),
        "cases": args.cases, "frames": args.frames, "size": args.size, "ct": args.ct, "settings": SETTINGS,
        "phantoms_s": round(t_phantoms, 1),
        "sequential_wall_s": round(seq_wall, 1), "sequential_per_case_s": {k: round(v, 1) for k, v in seq_times.items()},
        "sequential_failures": seq_fail,
        "batch_wall_s": round(batch_wall, 1), "batch_exit": bproc.returncode,
        "batch_engine_wall_s": first["engine_wall_s"],
        "speedup": round(seq_wall / batch_wall, 3),
        "speedup_engine_only": round(seq_wall / first["engine_wall_s"], 3),
        "sequential_stage_s": round(seq_stage_s, 1),
        "speedup_engine_vs_sequential_stages": round(seq_stage_s / first["engine_wall_s"], 3),
        "overhead_per_stage_s": round(overhead, 3),
        "overhead_inside_task_median_s": round(first["median_inside_s"] or 0.0, 3),
        "overhead_inside_task_max_s": round(first["max_inside_s"] or 0.0, 3),
        "dispatch_gap_median_s": round(first["median_dispatch_gap_s"] or 0.0, 3),
        "rerun_wall_s": round(rerun_wall, 1), "rerun_exit": rproc.returncode,
        "rerun_engine_wall_s": rerun["engine_wall_s"], "rerun_tasks": rerun_info["tasks"],
        "rerun_tasks_ran": rerun_info["tasks_ran"],
        "rerun_engine_s_per_stage": round(rerun["span_s"] * rerun["workers"] / max(1, rerun_info["tasks"]), 3),
        "rerun_startup_s": round(rerun["engine_wall_s"] - rerun["span_s"], 2),
        "dense_points_equal": seq_points == batch_points,
        "dense_points": {"sequential": seq_points, "batch": batch_points},
        "targets": {"speedup": 1.3, "overhead_per_stage_s": 0.5},
        "load_average_1min": {k: round(v, 1) for k, v in load.items()},
        "command": "nice -n 10 .venv/bin/python scripts/bench_batch.py " + " ".join(sys.argv[1:]),
        "note": "2-core machine shared with other engineers' jobs while measured (load varies between peers)",
    }
    print(json.dumps(result))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    md = f"""# Benchmark: `endorecon batch` vs one `endorecon run` per case

Command: `{result['command']}` (commit {result['commit']}, dask {result['dask']}, {result['cpus']} CPUs).
{args.cases} phantom cases (`endorecon phantom-cohort`, {args.frames} frames of {args.size}, CT: {args.ct}),
settings `{' '.join(SETTINGS)}`, fresh run folders for each peer.

| peer | wall (s) |
|---|---|
| sequential: `endorecon run` per case, 2 threads per stage | {result['sequential_wall_s']} |
| `endorecon batch --workers 2 --stage-threads 1` (process start, cluster start, report included) | {result['batch_wall_s']} |
| of which the engine from first submit to last result | {result['batch_engine_wall_s']} |
| the same batch again, nothing changed ({result['rerun_tasks_ran']} of {result['rerun_tasks']} tasks ran) | {result['rerun_wall_s']} |

- Speed-up: **{result['speedup']}×** (target ≥ 1.3×), whole commands against whole commands. Without any
  process start: the sequential runs spent {result['sequential_stage_s']} s inside their stages, the batch engine
  {result['batch_engine_wall_s']} s from first submission to last result: {result['speedup_engine_vs_sequential_stages']}×.
- Engine overhead per stage: **{result['overhead_per_stage_s']} s** (target ≤ 0.5 s) = median time inside a task
  outside its stage {result['overhead_inside_task_median_s']} s (max {result['overhead_inside_task_max_s']} s) + median
  dispatch gap {result['dispatch_gap_median_s']} s. Nothing-changed rerun: {result['rerun_engine_s_per_stage']} s of
  worker time per (up-to-date) stage, after {result['rerun_startup_s']} s from submission to the first task (the
  fresh workers import the pipeline).
- Same dense point counts in both peers: {result['dense_points_equal']}.
- {result['note']}: 1-minute load average {result['load_average_1min']}. Batch and sequential gain from
  idle cores only; on a machine already running more threads than cores both get the same share.
"""
    args.out.with_suffix(".md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
