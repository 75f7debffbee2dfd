"""``endorecon register``: similarity ICP of a cloud to the CT mesh -> ``registration.json``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import pipeline.config

HELP = "register a reconstructed cloud to the CT mesh (similarity ICP, automatic initialisation)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cloud", type=Path, help="point cloud (PLY, PCD, XYZ, NPY) in its own units")
    p.add_argument("--ct", type=Path, required=True, help="CT mesh in mm (ct_mesh.ply of the ct stage, or any STL/PLY/OBJ in mm)")
    p.add_argument("--out", type=Path, required=True, help="output folder (registration.json, aligned_cloud.ply)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--init", type=Path, default=None, metavar="T.json|T.txt",
                   help="initial T_ct_from_cloud (4x4); skips the automatic search")
    g.add_argument("--landmarks", type=Path, default=None, metavar="FILE",
                   help="paired landmarks, rows 'x y z X Y Z' (cloud, CT mm); >= 3 pairs")
    p.add_argument("--point-to-point", action="store_true", help="point-to-point metric (register.method)")
    p.add_argument("--rigid", action="store_true", help="keep the initial scale (register.estimate_scale=false)")


def main(args: argparse.Namespace, cfg: "pipeline.config.Config") -> int:
    from pipeline.register.stage import run

    c = cfg.register
    if args.point_to_point:
        c.method = "point_to_point"
    if args.rigid:
        c.estimate_scale = False
    res = run(c, cloud=args.cloud, ct_mesh=args.ct, out_dir=args.out, init=args.init, landmarks=args.landmarks)
    return 0 if res.success else 3  # results written; the registration is flagged as failed
