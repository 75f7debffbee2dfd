"""Rendering benchmark: ``python scripts/bench_phantom.py [--frames 60 --size 320x256 --repeats 3]``.

Prints one JSON line: median wall-clock frames/s and CPU seconds per frame (all threads) of
:class:`~pipeline.phantom.render.Renderer` on the default procedural airway, for each appearance
preset (``textured`` and ``realistic``, peers in the same process, motion blur included), after a
warm-up, with the versions and thread count. On a shared machine the CPU time per frame is the steadier
figure (a frame costs that much of two dedicated cores at most).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from pipeline._o3d import o3d
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.render import Renderer, camera_path, make_intrinsics
    from pipeline.phantom.texture import MucosaTexture

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--accuracy", nargs=2, action="append", metavar=("RUN", "PHANTOM"), default=None,
                    help="instead of timing the renderer: the accuracy figures of the pipeline run folder RUN made "
                         "from the phantom folder PHANTOM (pipeline.phantom.accuracy; repeatable), one JSON line each")
    args = ap.parse_args(argv)
    if args.accuracy:
        from pipeline.phantom.accuracy import run_accuracy

        for run_dir, ph in args.accuracy:
            print(json.dumps(dict(run_accuracy(run_dir, ph), bench="phantom_accuracy")))
        return 0
    from pipeline.config import from_dict, merge, to_dict
    from pipeline.phantom.presets import APPEARANCE_PRESETS

    base = PhantomConfig(seed=args.seed)
    base.endoscope.width, base.endoscope.height = (int(v) for v in args.size.split("x"))
    airway = make_airway(base.airway, base.seed)
    intr = make_intrinsics(base.endoscope)
    poses = camera_path(airway, base.path, args.frames, base.seed)
    results = {}
    for name, preset in APPEARANCE_PRESETS.items():
        cfg = from_dict(PhantomConfig, merge(to_dict(base), preset))
        r = Renderer(airway, intr, cfg.endoscope, MucosaTexture(cfg.texture, cfg.seed), cfg.seed)
        r.render(poses[0])  # warm-up
        fps, cpu = [], []
        for _ in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            for i, T in enumerate(poses):
                r.render(T, poses[i - 1] if i else None)
            fps.append(len(poses) / (time.perf_counter() - t0))
            cpu.append((time.process_time() - c0) / len(poses))
        results[name] = {"fps_median": round(statistics.median(fps), 2), "fps_all": [round(f, 2) for f in fps],
                         "cpu_s_per_frame_median": round(statistics.median(cpu), 4)}
    print(json.dumps({
        "bench": "phantom_render", "size": args.size, "frames": args.frames, "triangles": int(len(airway.faces)),
        "appearance": results,
        "realistic_over_textured_cpu": round(results["realistic"]["cpu_s_per_frame_median"]
                                             / results["textured"]["cpu_s_per_frame_median"], 2),
        "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "numpy": np.__version__, "open3d": o3d.__version__, "python": platform.python_version(),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
