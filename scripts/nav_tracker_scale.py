"""Metric scale from the phantom's tracker (0.5 mm / 0.5 deg RMS noise) with the real pipeline SfM.

For each seed: a phantom (video, tracker/ files), then the frames, sfm and tracker stages, then
the tracker's scale against the truth (the similarity of the SfM camera centres to the true ones).
Writes ``benchmarks/tracker_scale.json`` and ``.md``.

    OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/nav_tracker_scale.py --seeds 0 1 2 3 4 --work /tmp/nav_bench
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path

import numpy as np


def one(seed: int, work: Path, frames: int) -> dict:
    from pipeline import phantom
    from pipeline.config import load_config
    from pipeline.evaluate import camera_centres
    from pipeline.geometry import apply, decompose_similarity, rotation_angle_deg, umeyama
    from pipeline.orchestrate import Inputs, run_pipeline
    from pipeline.phantom import load_ground_truth

    ph = work / f"phantom{seed}"
    if not (ph / "tracker" / "tracker.yaml").is_file():
        pcfg = load_config(overrides=[f"phantom.seed={seed}", f"phantom.endoscope.frames={frames}", "phantom.write_ct=false"])
        phantom.run(pcfg.phantom, out_dir=ph)
    cfg = load_config(ph / "tracker" / "tracker.yaml")
    t = ph / "tracker"
    inp = Inputs(source=ph / "video.mp4", intrinsics=ph / "intrinsics.yaml", mask=ph / "mask.png",
                 tracker=t / "poses.csv", hand_eye=t / "hand_eye.txt", ct_from_tracker=t / "T_ct_from_tracker.txt")
    t0 = time.perf_counter()
    run_pipeline(cfg, inp, work / f"run{seed}", stages=["frames", "sfm", "tracker"])
    seconds = time.perf_counter() - t0
    gt = load_ground_truth(ph)
    est, true, _ = camera_centres(work / f"run{seed}", gt)
    s_true = decompose_similarity(umeyama(est, true))[0]
    tk = json.loads((work / f"run{seed}" / "tracker" / "tracker.json").read_text())
    truth = json.loads((ph / "ground_truth" / "tracker.json").read_text())
    T_trk = np.asarray(tk["T_tracker_from_cloud"])
    err_true_ct = np.linalg.norm(apply(np.asarray(truth["T_ct_from_tracker"]) @ T_trk, est) - true, axis=1)
    T_prior = np.asarray(tk["prior"]["T_ct_from_cloud"])
    err_prior = np.linalg.norm(apply(T_prior, est) - true, axis=1)
    R_rel = decompose_similarity(T_prior)[1].T @ decompose_similarity(umeyama(est, true))[1]
    return {
        "seed": seed, "keyframes": tk["keyframes_registered"], "matched": tk["keyframes_matched"],
        "scale_error_percent": 100 * (tk["scale_mm_per_unit"] / s_true - 1),
        "scale_std_percent": 100 * tk["scale_std_rel"],
        "residual_rms_mm": tk["residual_rms_mm"], "rotation_residual_median_deg": tk["rotation_residual_median_deg"],
        "inliers": tk["inliers"], "trusted": tk["trusted"],
        "centre_rms_mm_true_T_ct_from_tracker": float(np.sqrt(np.mean(err_true_ct**2))),
        "centre_rms_mm_prior": float(np.sqrt(np.mean(err_prior**2))),
        "prior_rotation_error_deg": rotation_angle_deg(R_rel),
        "prior_tolerance": tk["prior"]["tolerance"],
        "seconds_frames_sfm_tracker": seconds,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--work", type=Path, default=Path("/tmp/nav_bench"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/tracker_scale"))
    a = ap.parse_args()
    from pipeline.log import setup_logging

    setup_logging(-1)
    rows = []
    for s in a.seeds:
        rows.append(one(s, a.work, a.frames))
        print(json.dumps(rows[-1]), flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    errs = np.abs([r["scale_error_percent"] for r in rows])
    summary = {"target": "metric scale within 1 % of the truth from the tracker alone (0.5 mm / 0.5 deg RMS noise)",
               "max_abs_scale_error_percent": float(errs.max()), "median_abs_scale_error_percent": float(np.median(errs)),
               "all_within_1_percent": bool(np.all(errs < 1.0)), "rows": rows, "commit": commit,
               "machine": platform.platform(), "command": "OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/nav_tracker_scale.py "
               + " ".join(["--seeds", *map(str, a.seeds), "--frames", str(a.frames)])}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = ["# Metric scale from the navigation tracker (phantom)", "",
             f"Command: `{summary['command']}` (commit {commit}).", "",
             "Phantom: 40 frames at 25 frames/s along 30 mm, tracker 40 Hz on its own clock, 0.5 mm / 0.5 deg RMS noise,",
             "sensor 12 mm behind the lens (hand-eye), `T_ct_from_tracker` written 2 mm / 3 deg off. Pipeline frames -> sfm -> tracker;",
             "truth = similarity of the SfM camera centres to the true centres.", "",
             "| seed | keyframes | scale error % | stated 1-sigma % | residual mm RMS | rot. residual deg | centres mm (true T_ct_from_tracker) | centres mm (prior, 2 mm / 3 deg) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['matched']}/{r['keyframes']} | {r['scale_error_percent']:+.3f} | {r['scale_std_percent']:.3f} | "
                     f"{r['residual_rms_mm']:.3f} | {r['rotation_residual_median_deg']:.2f} | {r['centre_rms_mm_true_T_ct_from_tracker']:.3f} | "
                     f"{r['centre_rms_mm_prior']:.2f} |")
    lines += ["", f"Largest |scale error|: {errs.max():.3f} % (target < 1 %).", ""]
    a.out.with_suffix(".md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
