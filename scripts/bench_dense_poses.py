#!/usr/bin/env python
"""How much of the dense error on a phantom is the SfM's: the dense stage with the SfM poses and
with the phantom's true poses, on the same keyframes, in the same process.

    python scripts/bench_dense_poses.py --run RUN --phantom PHANTOM [--run RUN2 --phantom PHANTOM2 ...]
        [--set dense.KEY=VALUE ...] [--work DIR] [--json FILE]

``RUN`` is a run folder of ``endorecon run`` (or ``reconstruct``) made from the phantom folder
``PHANTOM``; its ``frames/`` and ``sfm/`` are used as they are. The *true-pose* model is the SfM
model with every image's pose replaced by the phantom's true pose, mapped into the SfM frame by
the similarity that best maps the SfM cameras (centres and orientations,
:func:`pipeline.evaluate.frame_alignment`) onto the true ones, the same similarity that maps both
clouds back for scoring. So the two runs differ in the poses only: same images,
masks, intrinsics, sparse points (depth range) and dense configuration (today's defaults plus
``--set``).

Per pose source it prints the cloud's median / p90 distance to the true surface (mm),
completeness (share of the seen true surface within 0.5 mm), points, and the depth maps'
relative error against the true depth (median, p90, share > 5 %), for the photometric maps and
for the accepted (consistent) pixels; then the ratio SfM / true; and one JSON line.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch / Open3D load OpenMP

import argparse  # noqa: E402
import dataclasses  # noqa: E402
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


def true_pose_model(run_dir: Path, gt, out_sfm: Path) -> tuple[np.ndarray, float]:
    """Write ``out_sfm/model`` (+ ``cameras.json``): the run's SfM model with the true poses.

    Returns (``T_ct_from_sfm`` similarity, camera-centre RMS of the SfM under it, mm).
    """
    import pycolmap

    from pipeline.evaluate import camera_frames, frame_alignment, median_true_depth_mm
    from pipeline.geometry import apply
    from pipeline.io_utils import read_json, write_json

    R_est, est, R_true, true, _ = camera_frames(run_dir, gt)
    T_ct_from_sfm = frame_alignment(R_est, est, R_true, true, median_true_depth_mm(gt))
    rms = float(np.sqrt(np.mean(np.sum((apply(T_ct_from_sfm, est) - true) ** 2, 1))))
    s = float(np.cbrt(np.linalg.det(T_ct_from_sfm[:3, :3])))
    R, t = T_ct_from_sfm[:3, :3] / s, T_ct_from_sfm[:3, 3]
    frame_of = {Path(n).stem: i for i, n in enumerate(gt.names)}

    def cam_from_sfm(stem: str) -> np.ndarray:
        T_ct_from_cam = gt.T_ct_from_camera[frame_of[stem]]
        R_sfm_from_cam = R.T @ T_ct_from_cam[:3, :3]
        centre_sfm = R.T @ (T_ct_from_cam[:3, 3] - t) / s
        M = np.eye(4)
        M[:3, :3] = R_sfm_from_cam.T
        M[:3, 3] = -R_sfm_from_cam.T @ centre_sfm
        return M

    rec = pycolmap.Reconstruction(str(run_dir / "sfm" / "model"))
    for im in rec.images.values():
        M = cam_from_sfm(Path(im.name).stem)
        rec.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(M[:3, :3]), M[:3, 3])
    (out_sfm / "model").mkdir(parents=True, exist_ok=True)
    rec.write(str(out_sfm / "model"))
    cams = read_json(run_dir / "sfm" / "cameras.json")
    for c in cams["images"]:
        M = cam_from_sfm(Path(c["name"]).stem)
        c["cam_from_world"] = M.tolist()
        c["center"] = (-M[:3, :3].T @ M[:3, 3]).tolist()
    write_json(out_sfm / "cameras.json", cams)
    shutil.copy(run_dir / "sfm" / "sfm.json", out_sfm / "sfm.json")
    return T_ct_from_sfm, rms


def depth_errors(depth_dir: Path, gt, scale: float, kind: str) -> dict:
    """Relative error of the ``kind`` depth maps (SfM units x ``scale`` = mm) against the true depth."""
    from pipeline.dense.colmap_io import read_colmap_array

    frame_of = {Path(n).stem: i for i, n in enumerate(gt.names)}
    rel, cover = [], []
    for f in sorted(depth_dir.glob(f"*.{kind}.bin")):
        i = frame_of.get(f.name.split(".")[0])
        if i is None:
            continue
        d, t = read_colmap_array(f) * scale, gt.depth_mm[i]
        seen = gt.valid[i] & (t > 0)
        ok = seen & (d > 0)
        rel.append(np.abs(d[ok] - t[ok]) / t[ok])
        cover.append(ok.sum() / max(1, seen.sum()))
    r = np.concatenate(rel) if rel else np.zeros(0)
    if not r.size:
        return {"pixels": 0}
    return {"pixels": int(r.size), "rel_median": float(np.median(r)), "rel_p90": float(np.quantile(r, 0.9)),
            "above_5pct": float(np.mean(r > 0.05)), "cover_median": float(np.median(cover))}


def dense_row(run_dir: Path, sfm_dir: Path, out_dir: Path, cfg, gt, T_ct_from_sfm: np.ndarray, seen) -> dict:
    from pipeline._o3d import o3d
    from pipeline.dense import stage
    from pipeline.dense.evaluate import cloud_accuracy
    from pipeline.geometry import apply

    t0 = time.perf_counter()
    stage.run(cfg, frames_dir=run_dir / "frames", sfm_dir=sfm_dir, out_dir=out_dir)
    dt = time.perf_counter() - t0
    cloud = np.asarray(o3d.io.read_point_cloud(str(out_dir / "cloud.ply")).points)
    acc = cloud_accuracy(apply(T_ct_from_sfm, cloud), gt, seen=seen)
    scale = float(np.cbrt(np.linalg.det(T_ct_from_sfm[:3, :3])))
    return {"dense_s": dt, "median_mm": acc["median_distance_mm"], "p90_mm": acc["p90_distance_mm"],
            "completeness": acc["completeness"], "points": int(acc["num_points"]),
            "depth_photometric": depth_errors(out_dir / "depth_maps", gt, scale, "photometric"),
            "depth_accepted": depth_errors(out_dir / "depth_maps", gt, scale, "geometric")}


def dense_config(overrides: list[str]):
    """Today's dense defaults with ``dense.KEY=VALUE`` overrides (not the run's own settings), no surface."""
    from pipeline.config import load_config

    cfg = load_config(None, [o if o.startswith("dense.") else f"dense.{o}" for o in overrides]).dense
    return dataclasses.replace(cfg, poisson_depth=0)  # the surface is not scored here


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, action="append", required=True, help="a run folder (repeatable)")
    ap.add_argument("--phantom", type=Path, action="append", required=True, help="its phantom folder (one per --run)")
    ap.add_argument("--set", action="append", default=[], metavar="dense.KEY=VALUE", help="dense config override")
    ap.add_argument("--work", type=Path, default=None, help="keep the dense outputs here (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None, help="append the JSON line to this file")
    args = ap.parse_args()
    if len(args.run) != len(args.phantom):
        ap.error("give one --phantom per --run")
    from pipeline.dense.evaluate import seen_surface_points
    from pipeline.phantom import load_ground_truth

    work = args.work or Path(tempfile.mkdtemp(prefix="dense_poses_"))
    rows = []
    for run_dir, ph in zip(args.run, args.phantom, strict=True):
        gt = load_ground_truth(ph)
        cfg = dense_config(args.set)
        w = work / run_dir.name
        shutil.rmtree(w, ignore_errors=True)
        T_ct_from_sfm, sfm_rms = true_pose_model(run_dir, gt, w / "sfm_true")
        seen = seen_surface_points(gt)
        row = {"run": str(run_dir), "phantom": str(ph), "sfm_centre_rms_mm": sfm_rms,
               "sfm_poses": dense_row(run_dir, run_dir / "sfm", w / "dense_sfm", cfg, gt, T_ct_from_sfm, seen),
               "true_poses": dense_row(run_dir, w / "sfm_true", w / "dense_true", cfg, gt, T_ct_from_sfm, seen)}
        rows.append(row)
    print(f"{'run':24s} {'poses':5s} {'median':>7s} {'p90':>7s} {'compl':>6s} {'points':>7s} {'depth med':>9s} "
          f"{'p90':>6s} {'>5%':>5s} {'acc med':>8s} {'p90':>6s} {'>5%':>5s}")
    for r in rows:
        for key in ("sfm_poses", "true_poses"):
            q, dp, da = r[key], r[key]["depth_photometric"], r[key]["depth_accepted"]
            print(f"{Path(r['run']).name[:24]:24s} {key[:4]:5s} {q['median_mm']:7.3f} {q['p90_mm']:7.3f} {q['completeness']:6.3f} "
                  f"{q['points']:7d} {dp.get('rel_median', np.nan):9.4f} {dp.get('rel_p90', np.nan):6.3f} "
                  f"{dp.get('above_5pct', np.nan):5.2f} {da.get('rel_median', np.nan):8.4f} {da.get('rel_p90', np.nan):6.3f} "
                  f"{da.get('above_5pct', np.nan):5.2f}")
        s, t = r["sfm_poses"], r["true_poses"]
        print(f"{'':24s} ratio SfM / true: median x{s['median_mm'] / t['median_mm']:.2f}, p90 x{s['p90_mm'] / t['p90_mm']:.2f}, "
              f"completeness x{s['completeness'] / max(t['completeness'], 1e-9):.2f}  (SfM centres {r['sfm_centre_rms_mm']:.3f} mm)")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    line = {"bench": "dense_poses", "commit": commit, "overrides": args.set, "cpus": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0], "rows": rows}
    print(json.dumps(line))
    if args.json:
        with open(args.json, "a") as fh:
            fh.write(json.dumps(line) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
