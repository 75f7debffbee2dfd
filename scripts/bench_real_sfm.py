"""SfM on the shared real sinus clips, one row per matching choice.

For each clip (``sinus-seq381-part1``, ``sinus-seq35`` under ``../shared/data``) the frames stage
runs once with its defaults; then the sfm stage runs once per matching variant on the same
keyframes. Per row: keyframes, registered frames in the largest model and in all fragments,
model sizes, 3-D points, mean track length, reprojection error, sfm time, and the camera-centre
error against the original authors' trajectory (``motion.yaml``) after a similarity fit, as %
of its path length (rms, median, max), and how well the reference's poses explain our image
observations beside our own poses (:func:`pipeline.sfm.reference.reference_pose_consistency`).

Usage::

    OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/bench_real_sfm.py \\
        --out benchmarks/real_sfm [--clips sinus-seq381-part1 sinus-seq35] [--variants default sift] [--merge]

Writes ``<out>.json`` (rows plus a ``meta`` line: versions, commit, machine) and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.frames import FramesConfig  # noqa: E402
from pipeline.frames import run as run_frames  # noqa: E402
from pipeline.sfm import SfmConfig  # noqa: E402
from pipeline.sfm import run as run_sfm  # noqa: E402
from pipeline.sfm.reference import centre_error, load_reference_folder, load_reference_poses  # noqa: E402
from pipeline.sfm.reference import reference_pose_consistency  # noqa: E402

DATA = ROOT.parent / "shared" / "data"

# name -> (description, SfmConfig overrides)
VARIANTS: dict[str, tuple[str, dict]] = {
    "sift-seq": ("SIFT, sequential window 10 (the previous default matching)", {"matcher": "sift", "exhaustive_max_frames": 0}),
    "sift": ("SIFT, all pairs", {"matcher": "sift"}),
    "sift-dsp-affine": ("SIFT with domain-size pooling + affine shape, all pairs",
                        {"matcher": "sift", "sift_domain_size_pooling": True, "sift_affine_shape": True}),
    "flow": ("optical-flow tracks only (DIS, shared grid keypoints)", {"matcher": "flow"}),
    "default": ("the defaults: matcher auto, which adds optical-flow tracks to SIFT (all pairs) on sparse-SIFT frames "
                "such as these", {}),
    "flow-halfres": ("SIFT + flow with DIS at half resolution (medium preset)",
                     {"flow_finest_scale": 1, "flow_preset": "medium"}),
    "no-final-ba": ("the defaults without the final robust bundle adjustment (the previous defaults)",
                    {"final_ba": False}),
    "fb-0.7": ("flow forward-backward limit 0.7 px (default 1.0)", {"flow_fb_max_px": 0.7}),
    "fb-0.5": ("flow forward-backward limit 0.5 px", {"flow_fb_max_px": 0.5}),
    "fb-0.3": ("flow forward-backward limit 0.3 px", {"flow_fb_max_px": 0.3}),
    "final-2px": ("final BA keeping observations up to 2 px", {"final_max_error_px": 2.0}),
    "flow-lk11": ("flow end points refined by OpenCV's Lucas-Kanade (11 px window)",
                  {"flow_refine_lk_px": 11, "flow_refine_gain": False}),
    "flow-dis": ("flow end points as DIS puts them, not refined (the default before the gain-compensated refinement)",
                 {"flow_refine_lk_px": 0}),
    "refine-intrinsics": ("focal length and principal point refined in bundle adjustment", {"refine_intrinsics": True}),
    "tri-2deg": ("smallest triangulation angle 2 deg (was 1)", {"min_tri_angle_deg": 2.0}),
    "flow-fill3": ("flow on frames whose masked pixels are filled smoothly (no static edge at the field of view or "
                   "the highlights)", {"flow_fill_masked_px": 3.0}),
    "flow-track4": ("flow tracks end after 4 keyframes (flow error adds up along a track)", {"flow_max_track_frames": 4}),
    "flow-track6": ("flow tracks end after 6 keyframes", {"flow_max_track_frames": 6}),
    "flow-track10": ("flow tracks end after 10 keyframes", {"flow_max_track_frames": 10}),
    "track4-fb0.5": ("flow tracks end after 4 keyframes, forward-backward limit 0.5 px",
                     {"flow_max_track_frames": 4, "flow_fb_max_px": 0.5}),
    "track6-fb0.5": ("flow tracks end after 6 keyframes, forward-backward limit 0.5 px",
                     {"flow_max_track_frames": 6, "flow_fb_max_px": 0.5}),
    "flow-anchor11": ("flow points re-aligned to their track's first keypoint (Lucas-Kanade, 11 px)",
                      {"flow_anchor_lk_px": 11}),
    "flow-eig2": ("flow seeded only where the structure tensor's smaller eigenvalue is >= 2e-4 (default 1e-4): "
                  "the faintest points carry the flow's noise bias", {"flow_min_eig": 2e-4}),
    "flow-eig3": ("flow seeded only where the smaller eigenvalue is >= 3e-4", {"flow_min_eig": 3e-4}),
    "flow-anchor11-renew": ("anchored flow, a point the anchor cannot follow anchored anew instead of ending its track",
                            {"flow_anchor_lk_px": 11, "flow_anchor_renew": True}),
    "flow-grid6": ("flow keypoint grid 6 px (default 8): more flow points per frame to average the flow's random error",
                   {"flow_grid_px": 6}),
    "flow-grid4": ("flow keypoint grid 4 px", {"flow_grid_px": 4}),
    "flow-gain15": ("flow end points refined with a gain and offset per 15 px window on smoothed frames (the tip light "
                    "brightens the wall it nears)", {"flow_refine_lk_px": 15, "flow_refine_gain": True}),
}


def calibration(data: Path, out: Path) -> Path:
    """PINHOLE calibration YAML from ``camera_intrinsics_per_view`` (f, cx, cy or fx, fy, cx, cy)."""
    v = [float(s) for s in (data / "camera_intrinsics_per_view").read_text(encoding="utf-8").split()]
    # sinus-seq35 holds one view's fx, fy, cx, cy; sinus-seq381-part1 f, cx, cy per view (see SOURCE.txt)
    if len(v) == 4:
        fx, fy, cx, cy = v
    else:
        fx = fy = v[0]
        cx, cy = v[1], v[2]
    out.write_text(yaml.safe_dump({"model": "PINHOLE", "width": 1920, "height": 1080, "fx": fx, "fy": fy,
                                   "cx": cx, "cy": cy, "dist": []}), encoding="utf-8")
    return out


def bench_clip(clip: str, variants: list[str], work: Path) -> list[dict]:
    data = DATA / clip
    calib = calibration(data, work / f"{clip}.yaml")
    t = time.perf_counter()
    fr = run_frames(FramesConfig(), source=data, intrinsics=calib, out_dir=work / clip / "frames",
                    mask=data / "undistorted_mask.bmp")
    frames_s = time.perf_counter() - t
    reference = load_reference_folder(data)
    reference_poses = load_reference_poses(data)
    rows = []
    for v in variants:
        desc, kw = VARIANTS[v]
        out = work / clip / f"sfm-{v}"
        t = time.perf_counter()
        err = None
        try:
            run_sfm(SfmConfig(min_registered_fraction=0.0, **kw), frames_dir=work / clip / "frames", out_dir=out)
        except Exception as exc:  # a failed variant is a result too
            err = str(exc)
        sfm_s = time.perf_counter() - t
        row = {"clip": clip, "variant": v, "description": desc, "overrides": kw, "source_frames": fr.num_source_frames,
               "keyframes": len(fr.names), "frames_s": round(frames_s, 1), "sfm_s": round(sfm_s, 1), "error": err}
        summary_path = out / "sfm.json"
        if summary_path.is_file():
            s = json.loads(summary_path.read_text(encoding="utf-8"))
            cams = json.loads((out / "cameras.json").read_text(encoding="utf-8"))
            centres = {im["name"]: np.array(im["center"]) for im in cams["images"]}
            ce = centre_error(centres, reference)
            # the reference is another SfM: how well do its poses explain our observations?
            cons = reference_pose_consistency(out / "model", reference_poses)
            worse = {str(k): v for k, v in cons.get("per_frame", {}).items() if v[1] > v[0] + 0.15}
            row.update({
                "registered_largest": s["registered"],
                "registered_in_fragments": s.get("registered_in_fragments", s["registered"]),
                "model_sizes": s["model_sizes"],
                "points": s["num_points3D"],
                "mean_track_length": round(s["mean_track_length"], 2),
                "reprojection_px": round(s["mean_reprojection_error_px"], 3),
                "centre_rms_pct": round(ce.get("rms_pct", float("nan")), 2),
                "centre_median_pct": round(ce.get("median_pct", float("nan")), 2),
                "centre_max_pct": round(ce.get("max_pct", float("nan")), 2),
                "timings": {k: round(x, 1) for k, x in s.get("timings", {}).items()},
                "final_ba": s.get("final_ba"),
                "consistency_ours_median_px": round(cons.get("ours_median_px", float("nan")), 3),
                "consistency_reference_median_px": round(cons.get("reference_median_px", float("nan")), 3),
                "reference_worse_frames": worse,
            })
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def meta() -> dict:
    import cv2
    import pycolmap

    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    return {"commit": commit, "pycolmap": pycolmap.__version__, "opencv": cv2.__version__, "python": platform.python_version(),
            "machine": platform.machine(), "cpus": os.cpu_count(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "load_average_1min": os.getloadavg()[0], "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def markdown(rows: list[dict], info: dict, command: str, runs: list[dict] | None = None) -> str:
    runs = runs or [{"clips": sorted({r["clip"] for r in rows}), "command": command, "meta": info}]
    lines = ["# SfM on real sinus frames, per matching choice", ""]
    for run in runs:
        m = run["meta"]
        lines += [
            f"{', '.join(run['clips'])} ({', '.join(run.get('variants', ['all variants']))}): `{run['command']}`, commit {m['commit'][:10]}, pycolmap {m['pycolmap']}, "
            f"OpenCV {m['opencv']}, {m['cpus']} CPUs (shared machine, 1-min load average "
            f"{m['load_average_1min']:.1f} at the end, {m['date_utc']}).",
            "",
        ]
    lines += [
        "Times are indicative on the shared machine: compare rows of one run only.",
        "",
        "Frames stage with its defaults (640x360 keyframes); `registered` = frames in the largest model; "
        "`fragments` = frames in all kept models; centre error = camera centres vs the original authors' "
        "`motion.yaml` after a similarity fit, as % of its path length. `reproj px` is the model's mean "
        "reprojection error (with the final BA: after its 1 px filter, so lower by construction). "
        "`med px ours / ref`: our observations' median reprojection error (median over frames) with our "
        "poses and with the reference poses put in their place (similarity-fitted; 3-D points "
        "re-optimised, intrinsics fixed): the reference is another SfM, not ground truth, and where its "
        "poses explain our images worse it is the reference that is off there.",
        "",
        "| clip | variant | keyframes | registered | fragments | models | points | track len | reproj px | "
        "centre rms % | median % | max % | med px ours / ref | sfm s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['clip']} | {r['variant']} | {r['keyframes']} | {r.get('registered_largest', '-')} | "
            f"{r.get('registered_in_fragments', '-')} | {r.get('model_sizes', '-')} | {r.get('points', '-')} | "
            f"{r.get('mean_track_length', '-')} | {r.get('reprojection_px', '-')} | {r.get('centre_rms_pct', '-')} | "
            f"{r.get('centre_median_pct', '-')} | {r.get('centre_max_pct', '-')} | "
            f"{r.get('consistency_ours_median_px', '-')} / {r.get('consistency_reference_median_px', '-')} | {r['sfm_s']} |"
        )
    lines += ["", "Frames where the reference poses explain our observations worse by more than 0.15 px "
              "(median px, ours / reference), `default` rows:", ""]
    for r in rows:
        if r["variant"] == "default" and "reference_worse_frames" in r:
            frames = ", ".join(f"{k} ({a:.2f} / {b:.2f})" for k, (a, b) in r["reference_worse_frames"].items())
            lines.append(f"- {r['clip']}: {frames or 'none'}")
    lines += ["", "Variants:", ""]
    seen = set()
    for r in rows:
        if r["variant"] not in seen:
            seen.add(r["variant"])
            lines.append(f"- `{r['variant']}`: {r['description']} (overrides {r['overrides']})")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "real_sfm")
    ap.add_argument("--clips", nargs="+", default=["sinus-seq381-part1", "sinus-seq35"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--work", type=Path, default=None, help="keep the run folders here (default: a temp folder)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the rows of other clips and variants already in <out>.json (rows of the same clip "
                         "and variant are replaced)")
    args = ap.parse_args()
    missing = [c for c in args.clips if not (DATA / c).is_dir()]
    if missing:
        print(f"shared data {', '.join(missing)} not found under {DATA}; nothing to measure", file=sys.stderr)
        return 2
    from pipeline.log import setup_logging

    setup_logging(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for clip in args.clips:
            rows += bench_clip(clip, args.variants, work)
    info = meta()
    command = "OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/bench_real_sfm.py " + " ".join(sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    runs = [{"clips": args.clips, "variants": args.variants, "command": command, "meta": info}]
    old_path = Path(f"{args.out}.json")
    if args.merge and old_path.is_file():
        old = json.loads(old_path.read_text(encoding="utf-8"))
        new_keys = {(r["clip"], r["variant"]) for r in rows}
        kept = [r for r in old.get("rows", []) if (r["clip"], r["variant"]) not in new_keys]
        kept_keys = {(r["clip"], r["variant"]) for r in kept}
        # an earlier run stays listed while some of its rows are kept
        runs = [r for r in old.get("runs", [])
                if any((c, v) in kept_keys for c in r["clips"] for v in r.get("variants", list(VARIANTS)))] + runs
        order = {v: i for i, v in enumerate(VARIANTS)}
        rows = sorted(kept + rows, key=lambda r: (r["clip"] != "sinus-seq381-part1", r["clip"], order.get(r["variant"], 99)))
    Path(f"{args.out}.json").write_text(json.dumps({"meta": info, "command": command, "runs": runs, "rows": rows},
                                                   indent=1) + "\n", encoding="utf-8")
    Path(f"{args.out}.md").write_text(markdown(rows, info, command, runs), encoding="utf-8")
    print(json.dumps({"meta": info}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
