#!/usr/bin/env python
"""SfM settings compared on phantoms by what they do downstream: camera centres and the dense cloud.

    python scripts/bench_sfm_phantoms.py --run RUN --phantom PHANTOM [--run RUN2 --phantom PHANTOM2 ...]
        --variant dis:sfm.flow_refine_lk_px=0 --variant default [--work DIR] [--json FILE]

``RUN`` is a run folder of ``endorecon run`` made from the phantom folder ``PHANTOM``; only its
``frames/`` are used. For each variant (``NAME`` or ``NAME:sfm.KEY=VALUE,sfm.KEY=VALUE``: today's
sfm defaults plus those overrides) the sfm stage and then the dense stage (today's defaults, no
surface) run on those keyframes, in this process. Scored against the phantom's truth, never
against the SfM: the camera centres after the best similarity fit to the true centres (rms, mm),
and the dense cloud mapped by the similarity that best maps the SfM cameras onto the true ones
(centres and orientations, :func:`pipeline.evaluate.frame_alignment`): median / p90 distance to
the true surface (mm), completeness (share of the seen true surface within 0.5 mm), points.
Prints one row per phantom and variant with the ratio of the dense median to the first
variant's, and one JSON line.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch / Open3D load OpenMP

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``NAME`` or ``NAME:sfm.K=V,sfm.K=V`` -> (name, overrides)."""
    name, _, rest = text.partition(":")
    sets = [s for s in rest.split(",") if s]
    for s in sets:
        if not s.startswith("sfm.") or "=" not in s:
            raise SystemExit(f"variant {text!r}: overrides are sfm.KEY=VALUE, comma-separated")
    return name, sets


def sfm_row(run_dir: Path, phantom: Path, sets: list[str], work: Path) -> dict:
    """sfm then dense on ``run_dir``'s keyframes with ``sets``; figures against ``phantom``'s truth."""
    from bench_dense_poses import dense_config, dense_row

    from pipeline.config import load_config
    from pipeline.dense.evaluate import seen_surface_points
    from pipeline.evaluate import camera_centres, camera_frames, frame_alignment, median_true_depth_mm
    from pipeline.geometry import apply, umeyama
    from pipeline.phantom import load_ground_truth
    from pipeline.sfm import run as run_sfm

    gt = load_ground_truth(phantom)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    (work / "frames").symlink_to((run_dir / "frames").resolve())
    cfg = load_config(None, sets).sfm
    t0 = time.perf_counter()
    run_sfm(cfg, frames_dir=work / "frames", out_dir=work / "sfm")
    sfm_s = time.perf_counter() - t0
    est, true, _ = camera_centres(work, gt)
    T = umeyama(est, true)
    centre_rms = float(np.sqrt(np.mean(np.sum((apply(T, est) - true) ** 2, 1))))
    R_est, C_est, R_true, C_true, _ = camera_frames(work, gt)
    T_ct_from_sfm = frame_alignment(R_est, C_est, R_true, C_true, median_true_depth_mm(gt))
    dense = dense_row(work, work / "sfm", work / "dense", dense_config([]), gt, T_ct_from_sfm, seen_surface_points(gt))
    return {"registered": int(len(est)), "frames": len(gt.names), "sfm_s": sfm_s, "centre_rms_mm": centre_rms, **dense}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, action="append", required=True, help="a run folder (repeatable)")
    ap.add_argument("--phantom", type=Path, action="append", required=True, help="its phantom folder (one per --run)")
    ap.add_argument("--variant", action="append", required=True, metavar="NAME[:sfm.KEY=VALUE,...]")
    ap.add_argument("--work", type=Path, default=None, help="keep the runs here (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if len(args.run) != len(args.phantom):
        raise SystemExit("give one --phantom per --run")
    variants = [parse_variant(v) for v in args.variant]
    work = args.work or Path(tempfile.mkdtemp(prefix="sfm_phantoms_"))
    rows = []
    for run_dir, ph in zip(args.run, args.phantom):
        for name, sets in variants:
            r = sfm_row(run_dir, ph, sets, work / f"{ph.name}_{name}")
            rows.append({"run": str(run_dir), "phantom": str(ph), "variant": name, "overrides": sets, **r})
            brief = {k: rows[-1][k] for k in ("phantom", "variant", "centre_rms_mm", "median_mm", "completeness")}
            print(json.dumps(brief), file=sys.stderr, flush=True)
    print(f"{'phantom':24s} {'variant':10s} {'reg':>7s} {'centres mm':>10s} {'median mm':>9s} {'p90 mm':>7s} "
          f"{'compl':>6s} {'points':>7s} {'median ratio':>12s}")
    for r in rows:
        first = next(q for q in rows if q["phantom"] == r["phantom"])
        print(f"{Path(r['phantom']).name[:24]:24s} {r['variant'][:10]:10s} {r['registered']:3d}/{r['frames']:<3d} "
              f"{r['centre_rms_mm']:10.3f} {r['median_mm']:9.3f} {r['p90_mm']:7.3f} {r['completeness']:6.1%} "
              f"{r['points']:7d} {r['median_mm'] / first['median_mm']:12.2f}")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                                text=True).stdout.strip()
    except OSError:
        commit = ""
    line = {"bench": "sfm_phantoms", "commit": commit, "cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0],
            "rows": rows}
    print(json.dumps(line))
    if args.json:
        args.json.write_text(json.dumps(line, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
