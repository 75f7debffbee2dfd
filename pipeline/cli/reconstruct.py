"""``endorecon reconstruct``: the frames, sfm and dense stages alone, into one run folder.

    endorecon reconstruct VIDEO_OR_FOLDER --intrinsics calib.yaml [--mask FILE] --out DIR

writes ``DIR/frames``, ``DIR/sfm`` and ``DIR/dense`` (cloud.ply, surface.ply; SfM units), with the
run folder's bookkeeping: a rerun skips finished stages, ``--force STAGE`` reruns one and what follows.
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
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="rerun STAGE and what follows")


def main(args: argparse.Namespace, cfg: "pipeline.config.Config") -> int:
    from pipeline.config import apply_overrides
    from pipeline.log import get_logger
    from pipeline.orchestrate import Inputs, run_pipeline

    log = get_logger(__name__)
    if args.fast:
        cfg = apply_overrides(cfg, ["dense.preset=fast"])
    inputs = Inputs(source=args.source, intrinsics=args.intrinsics, mask=args.mask)
    result = run_pipeline(cfg, inputs, args.out, stages=["frames", "sfm", "dense"], force=args.force)
    sf, de = result.summaries.get("sfm", {}), result.summaries.get("dense", {})
    log.info("reconstruct: %s/%s registered, %s dense points -> %s", sf.get("registered"), sf.get("total"),
             de.get("num_points", de.get("points")), args.out / "dense" / "cloud.ply")
    log.info("time per stage: %s", ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items()) or "all up to date")
    return 0
