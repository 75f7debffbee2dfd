"""``endorecon ct`` (earlier name ``ct-mesh``): CT mesh or volume -> ``ct_mesh.ply`` (mm, normals into the lumen)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import pipeline.config

HELP = "build the CT target mesh (mm, cleaned, normals into the lumen) from a mesh or a CT volume"


def _point(text: str) -> list[float]:
    try:
        xyz = [float(v) for v in text.split(",")]
    except ValueError:
        xyz = []
    if len(xyz) != 3:
        raise argparse.ArgumentTypeError(f"--seed-point {text!r}: use x,y,z in mm, e.g. 12.5,-40,88")
    return xyz


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", nargs="+", type=Path,
                   help="mesh file(s) (STL, PLY, OBJ, OFF, VTK, VTP, optionally .gz; several are merged) "
                        "or one CT volume (NIfTI, NRRD, MHA, DICOM folder)")
    p.add_argument("--out", type=Path, required=True, help="output folder (ct_mesh.ply, ct.json)")
    p.add_argument("--units", choices=["mm", "cm", "m"], default=None, help="units of a mesh input (ct.units)")
    p.add_argument("--threshold", type=float, default=None, metavar="HU", help="air/wall iso-value of a volume (ct.threshold_hu, default -400)")
    p.add_argument("--seed-point", type=_point, default=None, metavar="X,Y,Z", help="a point inside the airway (mm, image frame)")
    p.add_argument("--target-triangles", type=int, default=None, help="decimate to about this many triangles (ct.target_triangles)")


def main(args: argparse.Namespace, cfg: "pipeline.config.Config") -> int:
    from pipeline.ct.stage import run

    c = cfg.ct
    if args.units is not None:
        c.units = args.units
    if args.threshold is not None:
        c.threshold_hu = args.threshold
    if args.seed_point is not None:
        c.seed_point_mm = args.seed_point
    if args.target_triangles is not None:
        c.target_triangles = args.target_triangles
    run(c, source=list(args.source), out_dir=args.out)
    return 0
