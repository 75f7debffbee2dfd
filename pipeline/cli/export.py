"""``endorecon export RUN --slicer DIR``: a run's registration, models and camera path for 3D Slicer."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "export a registered run for 3D Slicer (ITK transform, LPS models, camera path as a markups curve)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, metavar="RUN", help="run folder of `endorecon run --ct ...`")
    p.add_argument("--slicer", type=Path, required=True, metavar="DIR", help="folder to write the Slicer files into")
    p.add_argument("--ct-space", choices=("auto", "LPS", "RAS"), default="auto",
                   help="frame of the run's CT: auto = LPS (a volume's physical frame, or a mesh saved by Slicer "
                        ">= 4.11); RAS for a mesh in RAS coordinates")


def main(args: argparse.Namespace, cfg) -> int:
    from pipeline.export.slicer import export_slicer
    from pipeline.log import get_logger

    res = export_slicer(args.run, args.slicer, ct_space=args.ct_space)
    log = get_logger("pipeline.export")
    for path in [res.transform, *res.models.values(), res.markups, res.trajectory_csv, res.readme]:
        if path is not None:
            log.info("wrote %s", path)
    if res.trajectory_json is not None:
        log.info("camera path in the CT frame: %s", res.trajectory_json)
    return 0
