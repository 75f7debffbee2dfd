"""Realism of the phantom: ``python scripts/phantom_realism.py --phantom runs/ph-realistic [--phantom ...]``.

Measures on the shared real sinus frames (``sinus-seq35``, ``sinus-seq381-part1``, resized to
640 x 360 as the frames stage does, with their masks) and on each phantom folder (frames decoded
from its ``video.mp4``) the statistics of :mod:`pipeline.phantom.realism` inside the field of
view; prints a table (each phantom's value and its difference to the mean of the real sets,
``ok`` within the issue's tolerance: +-25 % per image statistic, +-30 % for inlier matches per
pair) and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

TOL = {k: 0.25 for k in ("sift_per_kpx", "grad_median", "grad_p90", "psd_slope", "spec_fraction",
                         "spec_blob_median_ppm", "blur_lapvar")}
TOL["inliers_per_pair"] = 0.30


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from pipeline.phantom.realism import PSD_BAND_CPP, STAT_KEYS, compare, load_phantom, load_real, measure

    here = Path(__file__).resolve().parents[1]
    shared = here.parent / "shared" / "data"
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", type=Path, action="append", default=None,
                    help="real frame folder (default: ../shared/data/sinus-seq35 and sinus-seq381-part1)")
    ap.add_argument("--phantom", type=Path, action="append", default=[], help="phantom folder (repeatable)")
    ap.add_argument("--frames-dir", action="store_true", help="measure phantom frames/ (PNG) instead of video.mp4")
    ap.add_argument("--max-frames", type=int, default=0, help="at most this many frames per set (0 = all)")
    ap.add_argument("--erode-px", type=int, default=6, help="erode the field of view by this many px")
    ap.add_argument("--json-out", type=Path, default=None, help="also write the JSON record here")
    args = ap.parse_args(argv)
    real_dirs = args.real or [shared / "sinus-seq35", shared / "sinus-seq381-part1"]
    for d in real_dirs:
        if not d.is_dir():
            print(f"phantom_realism: error: real frame folder {d} not found; pass --real DIR", file=sys.stderr)
            return 2
    real = [measure(load_real(d, max_frames=args.max_frames), args.erode_px) for d in real_dirs]
    ref = {k: float(np.mean([getattr(r, k) for r in real])) for k in STAT_KEYS}
    ph = [measure(load_phantom(d, use_video=not args.frames_dir, max_frames=args.max_frames), args.erode_px)
          for d in args.phantom]
    rel = [compare(p, ref) for p in ph]
    cols = [r.name for r in real] + ["real mean"] + [p.name for p in ph]
    w = max(14, *(len(c) + 2 for c in cols))
    print(f"{'statistic':<24}" + "".join(f"{c:>{w}}" for c in cols))
    for k in STAT_KEYS:
        row = f"{k:<24}" + "".join(f"{getattr(r, k):>{w}.4g}" for r in real) + f"{ref[k]:>{w}.4g}"
        for p, d in zip(ph, rel):
            flag = "ok" if abs(d[k]) <= TOL[k] else "XX"
            row += f"{f'{getattr(p, k):.4g} ({100 * d[k]:+.0f}% {flag})':>{w}}"
        print(row)
    print(f"(sizes: " + ", ".join(f"{r.name} {r.width}x{r.height}" for r in real + ph)
          + f"; PSD band {PSD_BAND_CPP[0]}-{PSD_BAND_CPP[1]} cycles/px; gradient = unnormalised 3x3 Sobel)")
    rec = {
        "bench": "phantom_realism", "psd_band_cycles_per_px": list(PSD_BAND_CPP), "erode_px": args.erode_px,
        "tolerance": TOL, "real": [r.to_dict() for r in real], "real_mean": ref,
        "phantoms": [dict(p.to_dict(), relative_to_real=d, within_tolerance=all(abs(d[k]) <= TOL[k] for k in STAT_KEYS))
                     for p, d in zip(ph, rel)],
        "load_avg_1min": os.getloadavg()[0],
    }
    line = json.dumps(rec)
    print(line)
    if args.json_out:
        args.json_out.write_text(line + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
