"""Fragments end to end: phantom videos whose SfM splits, each fragment reconstructed and
registered on its own, judged against the phantom's true camera centres.

A stretch of frames in the middle of the video is smeared as when mucus or blood covers the lens
(Gaussian blur sigma 12 px, 30 % brightness); the track breaks there. Cases: the demo's airway
(40 frames 240x192, smear 16-23) and the nasal cavity of ``configs/phantom-nasal.yaml`` (48 frames
320x256, smear 20-27). Dense preset ``fast``. With ``--memory``, the dense stage is rerun in a
child process with ``dense.fragments`` false and true and its peak RSS compared.

    OMP_NUM_THREADS=2 nice -n 10 python scripts/bench_fragments.py --out runs/bench_fragments [--memory]

Prints one JSON line per case; ``--json FILE`` writes them all.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CASES = {
    "airway": dict(config=None, frames=40, size=(240, 192), smear=(16, 24)),
    "nasal": dict(config=ROOT / "configs" / "phantom-nasal.yaml", frames=48, size=(320, 256), smear=(20, 28)),
}


def _config(case: dict):
    from pipeline.config import load_config
    from pipeline.demo import DEMO_PRESET

    w, h = case["size"]
    sets = [f"phantom.endoscope.frames={case['frames']}", f"phantom.endoscope.width={w}",
            f"phantom.endoscope.height={h}", "phantom.write_ct=false", "phantom.write_video=false",
            "dense.preset=fast"]
    if case["config"] is None:
        return load_config(None, sets, base=DEMO_PRESET)
    return load_config(case["config"], sets)


def run_case(name: str, out: Path) -> dict:
    from pipeline import phantom
    from pipeline.geometry import apply, umeyama
    from pipeline.orchestrate import Inputs, run_pipeline
    from pipeline.phantom import load_ground_truth
    from pipeline.report.stage import load_cameras

    case = CASES[name]
    cfg = _config(case)
    root = out / name
    ph = root / "ph"
    if not (ph / "phantom.json").is_file():
        phantom.run(cfg.phantom, out_dir=ph)
    src = root / "video"
    shutil.rmtree(src, ignore_errors=True)
    shutil.copytree(ph / "frames", src)
    a, b = case["smear"]
    for p in sorted(src.glob("*.png"))[a:b]:
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), (cv2.GaussianBlur(img, (0, 0), 12) * 0.3).astype(np.uint8))
    run = root / "run"
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.perf_counter()
    res = run_pipeline(cfg, Inputs(source=src, intrinsics=ph / "intrinsics.yaml", mask=ph / "mask.png",
                                   ct=[ph / "ct_mesh.ply"]), run)
    wall = time.perf_counter() - t0
    gt = load_ground_truth(ph)
    true = {Path(n).stem: c for n, c in zip(gt.names, gt.camera_centres_mm, strict=True)}
    reg = json.loads((run / "register" / "register.json").read_text(encoding="utf-8"))
    dense = {f["id"]: f for f in json.loads((run / "dense" / "dense.json").read_text(encoding="utf-8"))["fragments"]}
    metrics = json.loads((run / "report" / "metrics.json").read_text(encoding="utf-8"))
    frags = []
    for e in reg.get("fragments") or []:
        C, names = load_cameras(run / "sfm" / e["path"] / "cameras.json")
        Q = np.array([true[n] for n in names])
        err = np.linalg.norm(apply(np.asarray(e["T_ct_from_cloud"]), C) - Q, axis=1)
        true_scale = float(np.cbrt(np.linalg.det(umeyama(C, Q, with_scale=True)[:3, :3])))
        row = next((r for r in metrics.get("fragments") or [] if r["id"] == e["id"]), {})
        frags.append({
            "id": e["id"], "frames": e["frames"], "first": names[0], "last": names[-1], "points": e["points"],
            "accepted_fraction_median": dense.get(e["id"], {}).get("accepted_fraction_median"),
            "success": e["success"], "scale": e["scale"], "true_scale": true_scale,
            "camera_rms_mm": float(np.sqrt(np.mean(err**2))),
            "median_to_ct_mm": (row.get("cloud_to_ct") or {}).get("median_mm"),
            "failure_reason": e["failure_reason"]})
    return {"case": name, "frames": case["frames"], "smeared": list(range(a, b)),
            "fragments": frags, "merged": metrics.get("merged"), "seconds": {k: round(v, 1) for k, v in res.seconds.items()},
            "wall_s": round(wall, 1)}


def dense_peak_rss(run: Path, fragments: bool) -> dict:
    """Peak RSS (MB) of the dense stage alone, in a child process, on a copy of ``run``."""
    code = f"""
import resource, sys, json
from pathlib import Path
from pipeline.dense import DenseConfig, run
cfg = DenseConfig(preset="fast", fragments={fragments})
out = Path(sys.argv[1])
r = run(cfg, frames_dir=Path(sys.argv[2]), sfm_dir=Path(sys.argv[3]), out_dir=out)
print(json.dumps({{"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "fragments": len(json.loads((out / "dense.json").read_text())["fragments"])}}))
"""
    out = run.parent / f"dense_mem_{int(fragments)}"
    shutil.rmtree(out, ignore_errors=True)
    p = subprocess.run([sys.executable, "-c", code, str(out), str(run / "frames"), str(run / "sfm")],
                       capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def _meta() -> dict:
    import os

    import pycolmap

    commit = subprocess.run(["git", "rev-parse", "--short=10", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "pipeline"], capture_output=True, text=True,
                                cwd=ROOT).stdout.strip())
    return {"commit": commit, "pipeline_dirty": dirty, "pycolmap": pycolmap.__version__, "cpus": os.cpu_count(),
            "load_average_end": os.getloadavg()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench_fragments"))
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--memory", action="store_true", help="also the dense stage's peak RSS, fragments off vs on")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    rows = []
    for name in args.cases:
        r = run_case(name, args.out)
        if args.memory:
            r["dense_peak_rss"] = {"largest_only": dense_peak_rss(args.out / name / "run", False),
                                   "every_fragment": dense_peak_rss(args.out / name / "run", True)}
        print(json.dumps(r), flush=True)
        rows.append(r)
    if args.json:
        args.json.write_text(json.dumps({"meta": _meta(), "command": " ".join(sys.argv), "rows": rows}, indent=1) + "\n",
                             encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
