#!/usr/bin/env python
"""Benchmark of the dense stage on the 60-frame 320x256 phantom: accuracy, completeness, time.

    python scripts/bench_dense.py [--phantom DIR] [--work DIR] [--preset quality fast] [--repeat N]

Generates the phantom (seed 0, 60 frames, 320x256, no CT) unless ``--phantom`` names one, runs the
frames and sfm stages once, then the dense stage per preset, and prints one JSON line per preset:
dense-stage time (median of ``--repeat`` runs), its breakdown, the cloud's accuracy against the
true surface after the camera-centre similarity (median / p90 distance, mm), completeness (the
fraction of the truly seen surface within 0.5 mm of the cloud), SfM figures, versions and commit.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch / Open3D load OpenMP

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def versions() -> dict:
    import numpy
    import pycolmap
    import torch

    from pipeline._o3d import o3d

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[1], check=False).stdout.strip()
    except OSError:
        commit = ""
    return {
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "pycolmap": pycolmap.__version__,
        "pycolmap_cuda": bool(pycolmap.has_cuda),
        "open3d": o3d.__version__,
        "commit": commit,
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phantom", type=Path, default=None, help="existing phantom folder (default: generate one)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/endorecon_bench_dense"), help="work folder")
    ap.add_argument("--preset", nargs="+", default=["quality", "fast"], choices=["quality", "fast"])
    ap.add_argument("--repeat", type=int, default=1, help="dense runs per preset (median time reported)")
    ap.add_argument("--frames", type=int, default=60, help="frames of a generated phantom")
    args = ap.parse_args(argv)

    from pipeline.dense import DenseConfig
    from pipeline.dense import run as dense
    from pipeline.dense.evaluate import phantom_accuracy
    from pipeline.frames import FramesConfig
    from pipeline.frames import run as frames
    from pipeline.sfm import SfmConfig
    from pipeline.sfm import run as sfm

    work = args.work
    ph = args.phantom
    if ph is None:
        from pipeline.phantom import PhantomConfig
        from pipeline.phantom import run as phantom

        ph = work / f"phantom_{args.frames}"
        if not (ph / "video.mp4").is_file():
            cfg = PhantomConfig(seed=0)
            cfg.write_ct = False
            cfg.endoscope.frames = args.frames
            phantom(cfg, out_dir=ph)
    source = ph / "video.mp4" if (ph / "video.mp4").is_file() else ph / "frames"
    t0 = time.perf_counter()
    frames(FramesConfig(), source=source, intrinsics=ph / "intrinsics.yaml", out_dir=work / "frames", mask=ph / "mask.png")
    t_frames = time.perf_counter() - t0
    t0 = time.perf_counter()
    sfm(SfmConfig(), frames_dir=work / "frames", out_dir=work / "sfm")
    t_sfm = time.perf_counter() - t0
    info = versions()
    for preset in args.preset:
        times, res = [], None
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            res = dense(DenseConfig(preset=preset), frames_dir=work / "frames", sfm_dir=work / "sfm",
                        out_dir=work / f"dense_{preset}")
            times.append(time.perf_counter() - t0)
        acc = phantom_accuracy(ph, work / "sfm", work / f"dense_{preset}")
        line = {
            "bench": "dense",
            "preset": preset,
            "phantom": str(ph),
            "dense_time_s": statistics.median(times),
            "dense_times_s": times,
            "dense_breakdown_s": res.timings_s,
            "frames_time_s": t_frames,
            "sfm_time_s": t_sfm,
            **acc,
            "targets": {"registered_fraction": 0.95, "camera_centre_rms_mm": 0.2, "num_points": 100000,
                        "median_distance_mm": 0.10, "p90_distance_mm": 0.4, "completeness": 0.70, "dense_time_s": 90},
            **info,
        }
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
