"""The whole ``endorecon run`` (no CT) on a real sinus clip of about 130 frames, against its budget.

The issue's budget is 5 minutes on 2 cores for an unseen real sequence of ~130 frames. The shared
clip ``sinus-seq381-part1`` has 64; played forwards and then back (``--there-and-back``, 127
frames, the turning frame once) it has the length of that sequence and the same work per frame
for every stage (the frames stage keeps every one; the way back is matched and reconstructed
anew). Prints per-stage seconds, the peak memory of the run's process, registered frames, points,
the camera centres against the original authors' ``motion.yaml`` (each traversal on its own
similarity, % of the path), how far apart the two copies of each frame end up, and a JSON line.

    OMP_NUM_THREADS=2 python scripts/bench_real_run.py --there-and-back --json benchmarks/real_run127.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_real_sfm import calibration  # noqa: E402

from pipeline.sfm.reference import centre_error, load_reference_folder  # noqa: E402


def _sequence(data: Path, out: Path, there_and_back: bool) -> list[str]:
    """Links ``out/00000000.jpg ...`` to the clip's frames (and back); returns the source names in order."""
    names = sorted(p.name for p in data.glob("*.jpg"))
    seq = names + (names[::-1][1:] if there_and_back else [])
    out.mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(seq):
        (out / f"{i:08d}.jpg").symlink_to(data / n)
    return seq


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="sinus-seq381-part1")
    ap.add_argument("--there-and-back", action="store_true", help="the clip forwards, then backwards")
    ap.add_argument("--work", type=Path, default=None, help="keep the sequence and run folder here")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    data = ROOT / ".." / "shared" / "data" / args.clip
    if not data.is_dir():
        print(f"{data}: shared data not found (this benchmark needs ../shared/data/{args.clip})", file=sys.stderr)
        return 2
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_real_run_"))
    seq = _sequence(data, work / "frames_in", args.there_and_back)
    calib = calibration(data, work / "calib.yaml")
    run = work / "run"
    cmd = [sys.executable, "-m", "pipeline", "run", str(work / "frames_in"), "--intrinsics", str(calib),
           "--mask", str(data / "undistorted_mask.bmp"), "--out", str(run), "-q"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    if proc.returncode != 0:
        print(proc.stderr[-2000:], file=sys.stderr)
        return proc.returncode
    stages = {k: v.get("seconds") for k, v in json.loads((run / "run.json").read_text())["stages"].items()}
    sfm = json.loads((run / "sfm" / "sfm.json").read_text())
    dense = json.loads((run / "dense" / "dense.json").read_text())
    cams = json.loads((run / "sfm" / "cameras.json").read_text())
    centres = {im["name"]: np.asarray(im["center"], float) for im in cams["images"]}
    reference = load_reference_folder(data)
    n_fwd = len(seq) if not args.there_and_back else (len(seq) + 1) // 2
    legs = {"forward": range(n_fwd)} | ({"backward": range(n_fwd, len(seq))} if args.there_and_back else {})
    errors = {}
    for leg, idx in legs.items():
        c = {Path(seq[i]).stem: centres[f"{i:08d}"] for i in idx if f"{i:08d}" in centres}
        errors[leg] = {k: round(v, 3) for k, v in centre_error(c, reference).items()}
    twice = None
    if args.there_and_back:  # the same image, registered once on the way in and once on the way back
        pairs = [(f"{n_fwd - 2 - j:08d}", f"{n_fwd + j:08d}") for j in range(len(seq) - n_fwd)]
        d = [np.linalg.norm(centres[a] - centres[b]) for a, b in pairs if a in centres and b in centres]
        path_sfm = errors["forward"]["path_length"] / errors["forward"]["scale"]
        twice = {"median_pct": round(100 * float(np.median(d)) / path_sfm, 3), "max_pct": round(100 * float(np.max(d)) / path_sfm, 3)}
    row = {
        "bench": "real_run", "clip": args.clip, "there_and_back": args.there_and_back, "frames": len(seq),
        "wall_s": round(wall, 1), "budget_s": 300, "stages_s": stages, "peak_rss_mb": round(peak_mb),
        "registered": sfm["registered"], "model_sizes": sfm["model_sizes"], "sparse_points": sfm["num_points3D"],
        "mean_track_length": round(sfm["mean_track_length"], 2), "dense_points": dense.get("num_points"),
        "accepted_fraction_median": round(dense.get("accepted_fraction_median", float("nan")), 3),
        "centre_error": errors, "same_frame_twice": twice,
        "cpus": os.cpu_count(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "load_average_1min": os.getloadavg()[0], "python": platform.python_version(),
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip(),
    }
    print(f"{args.clip}: {len(seq)} frames, whole run {wall:.0f} s (budget 300 s), peak {peak_mb:.0f} MB; "
          f"{sfm['registered']} registered in models {sfm['model_sizes']}; centres "
          + ", ".join(f"{k} {v.get('rms_pct')} %" for k, v in errors.items()) + " of the path (RMS)")
    print(json.dumps(row))
    if args.json:
        args.json.write_text(json.dumps(row, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
