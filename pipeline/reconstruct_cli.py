"""``endorecon reconstruct``: the frames, sfm and dense stages alone, into one run folder.

    endorecon reconstruct VIDEO_OR_FOLDER --intrinsics calib.yaml [--mask FILE] --out DIR

writes ``DIR/frames``, ``DIR/sfm`` and ``DIR/dense`` (cloud.ply, surface.ply; SfM units).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import pipeline.config

HELP = "video or image folder -> keyframes, SfM and a dense cloud + surface (stages frames, sfm, dense)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", type=Path, metavar="VIDEO_OR_FOLDER", help="video file (mp4/avi/mkv) or folder of images")
    p.add_argument("--intrinsics", type=Path, required=True,
                   help="calibration YAML: model, width, height, fx, fy, cx, cy, dist")
    p.add_argument("--mask", type=Path, default=None,
                   help="fixed valid-pixel mask image (white = valid); default: detect the field of view")
    p.add_argument("--out", type=Path, required=True, help="run folder (receives frames/, sfm/, dense/)")
    p.add_argument("--fast", action="store_true", help="dense preset 'fast' (half resolution, fewer hypotheses)")


def main(args: argparse.Namespace, cfg: "pipeline.config.Config") -> int:
    import time

    from pipeline import dense, frames, sfm
    from pipeline.log import get_logger

    log = get_logger(__name__)
    if args.fast:
        cfg.dense.preset = "fast"
    out: Path = args.out
    times = {}
    t0 = time.perf_counter()
    fr = frames.run(cfg.frames, source=args.source, intrinsics=args.intrinsics, out_dir=out / "frames", mask=args.mask)
    times["frames"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sf = sfm.run(cfg.sfm, frames_dir=out / "frames", out_dir=out / "sfm")
    times["sfm"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    de = dense.run(cfg.dense, frames_dir=out / "frames", sfm_dir=out / "sfm", out_dir=out / "dense")
    times["dense"] = time.perf_counter() - t0
    log.info(
        "reconstruct: %d keyframes, %d/%d registered, %d dense points -> %s",
        len(fr.names), sf.registered, sf.total, de.num_points, de.cloud_path,
    )
    log.info("time per stage: %s", ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
    return 0
