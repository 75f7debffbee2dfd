"""Optical-flow tracks of the sfm stage against a phantom's truth, one row per setting.

The sfm stage's flow tracks (``pipeline.sfm.flow.track`` with the stage's settings) are run on the
keyframes the frames stage makes from a phantom's ``video.mp4`` (every frame kept, its masks:
field of view minus highlights). Each tracked point of frame i is lifted to the CT frame with
the phantom's true depth and pose and projected into frame i+1 with the true pose of that frame:
the distance to where the flow put it is the step error (px). The same from the frame where the
track began gives the accumulated error by track age. Neither the tracks nor the truth come from
the SfM, so this measures the flow alone.

    python scripts/bench_flow_truth.py --phantom runs/ph-realistic --phantom runs/ph-textured \\
        --variants nofill default --json benchmarks/flow_truth.json

Prints a table (median / p90 step error, share above 1 and 3 px, true and tracked motion, the
mean signed error along the true motion of the steps off by less than 3 px (< 0: the flow falls
short), accumulated error at ages 4 and 8) with the ratio of each variant's p90 to the first variant's,
and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VARIANTS: dict[str, dict] = {
    "default": {},
    "nofill": {"flow_fill_masked_px": 0.0},
    "fill3": {"flow_fill_masked_px": 3.0},
    "fill6": {"flow_fill_masked_px": 6.0},
    "medium": {"flow_preset": "medium"},
    "lk11": {"flow_refine_lk_px": 11, "flow_refine_gain": False},
    "dis": {"flow_refine_lk_px": 0},
    "lk15": {"flow_refine_lk_px": 15, "flow_refine_gain": False},
}


def _frames(phantom: Path, work: Path) -> Path:
    from pipeline.frames import FramesConfig
    from pipeline.frames import run as frames

    out = work / "frames"
    if not (out / "images").is_dir():
        frames(FramesConfig(max_frames=0, min_view_change=0.0), source=phantom / "video.mp4",
               intrinsics=phantom / "intrinsics.yaml", out_dir=out, mask=phantom / "mask.png")
    return out


def flow_truth(phantom: Path, frames_dir: Path, overrides: dict) -> dict:
    """Step and accumulated errors of the flow tracks of ``frames_dir`` against ``phantom``'s truth."""
    import cv2

    from pipeline.phantom import load_ground_truth
    from pipeline.sfm import SfmConfig
    from pipeline.sfm import flow as fl
    from pipeline.sfm.stage import flow_track_options

    gt = load_ground_truth(phantom)
    intr = gt.intrinsics
    fx, fy, cx, cy = intr.fx, intr.fy, intr.cx, intr.cy
    h, w = gt.depth_mm.shape[1:]
    if intr.model != "PINHOLE":  # the truth is lifted and projected on the phantom's own pinhole grid
        raise SystemExit(f"{phantom}: camera model {intr.model}; this benchmark handles PINHOLE phantoms only")
    index = {n: i for i, n in enumerate(gt.names)}
    names = sorted(p.name for p in (frames_dir / "images").glob("*.png") if p.name in index)
    grays = [cv2.cvtColor(cv2.imread(str(frames_dir / "images" / n)), cv2.COLOR_BGR2GRAY) for n in names]
    masks = [cv2.imread(str(frames_dir / "masks" / n), cv2.IMREAD_GRAYSCALE) > 127 for n in names]
    t0 = time.perf_counter()
    tr = fl.track(grays, masks, **flow_track_options(SfmConfig(**overrides)))
    t_flow = time.perf_counter() - t0
    gi = [index[n] for n in names]

    def lift(k: int, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = gi[k]
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
        z = gt.depth_mm[i][v, u].astype(np.float64)
        ok &= gt.valid[i][v, u]
        X = np.stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z], 1)
        T = gt.T_ct_from_camera[i]
        return X @ T[:3, :3].T + T[:3, 3], ok

    def project(k: int, X: np.ndarray) -> np.ndarray:
        T = np.linalg.inv(gt.T_ct_from_camera[gi[k]])
        Xc = X @ T[:3, :3].T + T[:3, 3]
        return np.stack([fx * Xc[:, 0] / Xc[:, 2] + cx, fy * Xc[:, 1] / Xc[:, 2] + cy], 1)

    step, true_motion, flow_motion, along = [], [], [], []
    birth: dict[int, tuple[int, np.ndarray]] = {}
    by_age: dict[int, list[float]] = {}
    for k in range(len(names)):
        for tid, p in zip(tr.track_ids[k].tolist(), tr.keypoints[k]):
            if tid not in birth:
                birth[tid] = (k, p.astype(np.float64))
            elif birth[tid][0] < k:
                k0, p0 = birth[tid]
                X, ok = lift(k0, p0[None])
                if ok[0]:
                    by_age.setdefault(k - k0, []).append(float(np.linalg.norm(project(k, X)[0] - p)))
        if k + 1 < len(names):
            _, a, b = np.intersect1d(tr.track_ids[k], tr.track_ids[k + 1], return_indices=True)
            pa, pb = tr.keypoints[k][a].astype(np.float64), tr.keypoints[k + 1][b].astype(np.float64)
            X, ok = lift(k, pa)
            q = project(k + 1, X)
            step.append(np.linalg.norm(q - pb, axis=1)[ok])
            true_motion.append(np.linalg.norm(q - pa, axis=1)[ok])
            # signed error along the true motion: < 0 where the flow falls short
            along.append((np.einsum("ij,ij->i", pb - q, q - pa) / np.maximum(np.linalg.norm(q - pa, axis=1), 1e-9))[ok])
            flow_motion.append(np.linalg.norm(pb - pa, axis=1)[ok])
    e = np.concatenate(step) if step else np.zeros(0)
    tm, fm = (np.concatenate(true_motion), np.concatenate(flow_motion)) if step else (np.zeros(0), np.zeros(0))
    al = np.concatenate(along) if step else np.zeros(0)
    al = al[e < 3]  # the bias of the bulk, not of the blunders

    def age(n: int) -> float | None:
        v = by_age.get(n)
        return float(np.median(v)) if v else None

    return {
        "frames": len(names), "keypoints_per_frame": float(np.mean([len(k) for k in tr.keypoints])),
        "mean_track_length": tr.mean_track_length(), "steps": int(len(e)),
        "step_median_px": float(np.median(e)) if len(e) else None,
        "step_p90_px": float(np.quantile(e, 0.9)) if len(e) else None,
        "step_above_1px": float(np.mean(e > 1)) if len(e) else None,
        "step_above_3px": float(np.mean(e > 3)) if len(e) else None,
        "true_motion_median_px": float(np.median(tm)) if len(tm) else None,
        "flow_motion_median_px": float(np.median(fm)) if len(fm) else None,
        "along_motion_mean_px": float(np.mean(al)) if len(al) else None,
        "age4_median_px": age(4), "age8_median_px": age(8), "flow_s": t_flow,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phantom", type=Path, action="append", required=True, help="a phantom folder (repeatable)")
    ap.add_argument("--variants", nargs="+", default=["nofill", "default"], choices=list(VARIANTS))
    ap.add_argument("--work", type=Path, default=None, help="keep the keyframes here (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="flow_truth_"))
    rows = []
    for ph in args.phantom:
        frames_dir = _frames(ph, work / ph.name)
        for v in args.variants:
            r = {"phantom": str(ph), "variant": v, "overrides": VARIANTS[v], **flow_truth(ph, frames_dir, VARIANTS[v])}
            rows.append(r)
    print(f"{'phantom':28s} {'variant':8s} {'kp/fr':>6s} {'track':>5s} {'med px':>7s} {'p90 px':>7s} {'>1px':>5s} {'>3px':>5s} "
          f"{'true':>5s} {'flow':>5s} {'along':>6s} {'age4':>5s} {'age8':>5s} {'p90 ratio':>9s}")

    def f(x, fmt):
        return format(x, fmt) if x is not None else "-"

    for r in rows:
        first = next(q for q in rows if q["phantom"] == r["phantom"])
        ratio = r["step_p90_px"] / first["step_p90_px"] if r["step_p90_px"] and first["step_p90_px"] else None
        print(f"{Path(r['phantom']).name[:28]:28s} {r['variant']:8s} {r['keypoints_per_frame']:6.0f} {r['mean_track_length']:5.2f} "
              f"{f(r['step_median_px'], '7.3f')} {f(r['step_p90_px'], '7.3f')} {f(r['step_above_1px'], '5.2f')} "
              f"{f(r['step_above_3px'], '5.2f')} {f(r['true_motion_median_px'], '5.2f')} {f(r['flow_motion_median_px'], '5.2f')} {f(r['along_motion_mean_px'], '+6.3f')} "
              f"{f(r['age4_median_px'], '5.2f')} {f(r['age8_median_px'], '5.2f')} {f(ratio, '9.2f')}")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = ""
    import cv2

    line = {"bench": "flow_truth", "commit": commit, "opencv": cv2.__version__, "cpus": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0], "rows": rows}
    print(json.dumps(line))
    if args.json:
        args.json.write_text(json.dumps(line, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
