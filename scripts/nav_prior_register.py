"""Registration with and without the tracker prior on phantom airways, curved and straight.

Per seed: a procedural airway (odd seeds: a straight, featureless stretch: no bend, round
cross-section), the phantom's camera path, the cloud the cameras see (rays cast from the true
poses through a 100 deg field of view, 0.1 mm noise, 5 % outliers) in an unknown similarity
frame, the SfM cameras in that frame, and the phantom's tracker file (0.5 mm / 0.5 deg RMS noise,
own clock, hand-eye; ``T_ct_from_tracker`` written 2 mm / 3 deg off). The tracker stage gives the
prior; the registration runs automatically (no prior) and from the prior. Success: the
registration says so and the camera centres land within 0.3 mm RMS of the truth.

    OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/nav_prior_register.py --seeds 0 1 2 3 4 5 6 7 8 9
"""

from __future__ import annotations

import argparse
import inspect
import json
import platform
import subprocess
import time
from pathlib import Path

import numpy as np


def visible_cloud(V, F, poses, rng, n_points=20000, fov_deg=100.0, rays=40, noise_mm=0.1, outliers=0.05):
    from pipeline._o3d import o3d
    from tests.fixtures.registration import cone_directions

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    d_cam = cone_directions(fov_deg, rays)
    hits = []
    for T in poses:
        d = d_cam @ T[:3, :3].T
        o = np.repeat(T[None, :3, 3], len(d), axis=0)
        r = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))
        t = r["t_hit"].numpy()
        ok = np.isfinite(t) & (t < 40.0)
        hits.append(o[ok] + d[ok] * t[ok, None])
    P = np.concatenate(hits)
    P = P[rng.choice(len(P), size=min(n_points, len(P)), replace=False)]
    P = P + rng.normal(size=P.shape) * noise_mm
    n_out = int(len(P) * outliers)
    lo, hi = P.min(0), P.max(0)
    return np.concatenate([P, rng.uniform(lo, hi, size=(n_out, 3))])


TOL_K = 3.0
METHODS: list[str] | None = None


def one(seed: int, work: Path, frames: int, path_mm: float) -> dict:
    from pipeline.geometry import apply, invert, make_similarity, random_rotation
    from pipeline.nav import stage as tracker_stage
    from pipeline.nav.config import TrackerConfig
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.render import camera_path
    from pipeline.phantom.tracker import write_tracker
    from pipeline.register import RegisterConfig, register_points
    from pipeline.register.tree import build_tree
    from tests.nav.conftest import write_run

    straight = seed % 2 == 1
    cfg = PhantomConfig(seed=seed)
    if straight:  # a straight stretch whose wall fixes neither the slide along it nor the roll about it
        cfg.airway.bend_mm = 0.0
        cfg.airway.ellipticity = 0.0
        cfg.airway.bump_amplitude = 0.0
        cfg.airway.radius_variation = 0.0
        cfg.path.lateral_offset = 0.0
    cfg.path.length_mm = path_mm
    airway = make_airway(cfg.airway, seed)
    poses = camera_path(airway, cfg.path, frames, seed)
    rng = np.random.default_rng(seed + 1000)
    V, F = airway.vertices_mm, airway.faces
    cloud_ct = visible_cloud(V, F, poses, rng)
    T_ct_from_cloud_true = make_similarity(float(np.exp(rng.uniform(np.log(0.2), np.log(5.0)))), random_rotation(rng),
                                           rng.normal(size=3) * 30)
    T_cloud_from_ct = invert(T_ct_from_cloud_true)
    cloud = apply(T_cloud_from_ct, cloud_ct)
    d = work / f"seed{seed}"
    write_tracker(d / "phantom", poses, 25.0, seed)
    keyframes = np.arange(frames)
    write_run(d / "run", poses, keyframes, T_cloud_from_ct)
    tcfg = TrackerConfig(time_offset_s=1234.5, frame_rate_hz=25.0)
    tr = tracker_stage.run(tcfg, frames_dir=d / "run" / "frames", sfm_dir=d / "run" / "sfm",
                           poses=d / "phantom" / "tracker" / "poses.csv", hand_eye=d / "phantom" / "tracker" / "hand_eye.txt",
                           ct_from_tracker=d / "phantom" / "tracker" / "T_ct_from_tracker.txt", out_dir=d / "run" / "tracker")
    prior = json.loads(tr.prior_path.read_text()) if tr.prior_path else None
    centres_cloud = apply(T_cloud_from_ct, poses[:, :3, 3])

    def centre_rms(T):
        return float(np.sqrt(np.mean(np.sum((apply(T, centres_cloud) - poses[:, :3, 3]) ** 2, axis=1))))

    tree = build_tree(V, F)
    rcfg = RegisterConfig(seed=seed, threads=2)
    out = {"seed": seed, "straight": straight, "tracker_trusted": tr.trusted,
           "tracker_scale_error_percent": 100 * (tr.scale_mm_per_unit / float(np.cbrt(np.linalg.det(T_ct_from_cloud_true[:3, :3]))) - 1)}
    if prior:
        out["prior_centre_rms_mm"] = centre_rms(np.asarray(prior["T_ct_from_cloud"]))
        out["prior_tolerance"] = prior["tolerance"]
    runs = {"auto": {}}
    params = inspect.signature(register_points).parameters
    if "cameras" in params:  # the registration's camera search (and its prior, below)
        runs["auto_cameras"] = {"cameras": centres_cloud}
    if prior:
        runs["prior_as_init"] = {"T_init": np.asarray(prior["T_ct_from_cloud"])}
        if "prior" in params and "cameras" in params:  # the registration's prior with a tolerance
            from pipeline.register.search import Prior

            tol = dict(prior["tolerance"])
            tol["translation_mm"] *= TOL_K / 3.0  # prior_tolerance() is 3 x (stated accuracy + fit error)
            tol["rotation_deg"] *= TOL_K / 3.0
            runs["prior_with_tolerance"] = {"cameras": centres_cloud, "prior": Prior(
                np.asarray(prior["T_ct_from_cloud"]), tol["translation_mm"], tol["rotation_deg"], tol["scale_ratio"])}
    for name, kw in runs.items():
        if METHODS and name not in METHODS:
            continue
        t0 = time.perf_counter()
        reg = register_points(cloud, tree, V, F, rcfg, **kw)
        rms = centre_rms(reg.T_ct_from_cloud)
        out[name] = {"success_flag": bool(reg.success), "centre_rms_mm": rms, "ok": bool(reg.success and rms <= 0.3),
                     "failure_reason": reg.failure_reason, "seconds": time.perf_counter() - t0}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--path-mm", type=float, default=30.0)
    ap.add_argument("--work", type=Path, default=Path("/tmp/nav_prior"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/tracker_prior"))
    ap.add_argument("--tolerance-k", type=float, default=3.0,
                    help="prior tolerance = k x (stated accuracy + fit error); the stage uses 3")
    ap.add_argument("--methods", nargs="+", default=None, help="only these registrations (default all)")
    ap.add_argument("--from-log", type=Path, default=None, help="tabulate the JSON lines of an earlier run instead of running")
    a = ap.parse_args()
    global TOL_K, METHODS
    TOL_K, METHODS = a.tolerance_k, a.methods
    from pipeline.log import setup_logging

    setup_logging(-1)
    rows = []
    if a.from_log:  # the JSON lines a run printed (e.g. one stopped before its last seed)
        rows = [json.loads(line) for line in a.from_log.read_text().splitlines() if line.startswith("{")]
        a.seeds = [r["seed"] for r in rows]
    for s in ([] if a.from_log else a.seeds):
        rows.append(one(s, a.work, a.frames, a.path_mm))
        print(json.dumps(rows[-1]), flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    methods = [m for m in ("auto", "auto_cameras", "prior_as_init", "prior_with_tolerance") if any(m in r for r in rows)]
    summary = {m: {"ok": sum(r[m]["ok"] for r in rows if m in r), "of": sum(m in r for r in rows),
                   "ok_straight": sum(r[m]["ok"] for r in rows if m in r and r["straight"]),
                   "max_centre_rms_mm_of_flagged_success": max([r[m]["centre_rms_mm"] for r in rows if m in r and r[m]["success_flag"]],
                                                               default=float("nan"))} for m in methods}
    cmd = ("OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/nav_prior_register.py --seeds " + " ".join(map(str, a.seeds))
           + (f" --tolerance-k {a.tolerance_k:g}" if a.tolerance_k != 3.0 else "")
           + (" --methods " + " ".join(a.methods) if a.methods else ""))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps({"summary": summary, "rows": rows, "commit": commit, "command": cmd,
                                                      "machine": platform.platform()}, indent=2) + "\n")
    lines = ["# Registration with the tracker prior (phantom airways)", "", f"Command: `{cmd}` (commit {commit}).", "",
             "Odd seeds: a straight, round, featureless stretch (no bend, no ellipticity, no bumps, constant radius).",
             "Prior = `T_ct_from_tracker` (2 mm / 3 deg off) composed with the tracker similarity. ok = the registration",
             "reports success and the camera centres are within 0.3 mm RMS of the truth.", "",
             "| seed | straight | prior centres mm | " + " | ".join(f"{m}: ok / flag / centres mm" for m in methods) + " |",
             "|---|---|---|" + "---|" * len(methods)]
    for r in rows:
        cells = [f"{'yes' if r[m]['ok'] else 'no'} / {'ok' if r[m]['success_flag'] else 'failed'} / {r[m]['centre_rms_mm']:.3f}"
                 if m in r else "-" for m in methods]
        lines.append(f"| {r['seed']} | {'yes' if r['straight'] else 'no'} | {r.get('prior_centre_rms_mm', float('nan')):.2f} | "
                     + " | ".join(cells) + " |")
    lines += [""] + [f"- {m}: {v['ok']}/{v['of']} ok ({v['ok_straight']} of the straight ones)" for m, v in summary.items()] + [""]
    a.out.with_suffix(".md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
