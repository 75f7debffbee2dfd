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
                   help="rough T_ct_from_cloud (4x4): a prior (with --cameras the search is restricted to "
                        "--init-tolerance around it; without, a local ICP start)")
    g.add_argument("--landmarks", type=Path, default=None, metavar="FILE",
                   help="paired landmarks, rows 'x y z X Y Z' (cloud, CT mm); >= 3 pairs")
    p.add_argument("--cameras", type=Path, default=None, metavar="FILE",
                   help="camera centres in the cloud's frame: the sfm stage's cameras.json, a COLMAP model "
                        "folder (sparse/0) or N x 3 text; "
                        "enables the camera search and the free-space checks")
    p.add_argument("--init-tolerance", default=None, metavar="15mm,30deg,2x",
                   help="how far the truth may be from --init / --landmarks (register.init_tolerance_*); "
                        "with --cameras the search is restricted to that neighbourhood")
    p.add_argument("--units", default="mm", choices=["mm", "cm", "m"], help="units of the CT mesh (default mm)")
    p.add_argument("--point-to-point", action="store_true", help="point-to-point metric (register.method)")
    p.add_argument("--rigid", action="store_true", help="keep the initial scale (register.estimate_scale=false)")


def main(args: argparse.Namespace, cfg: "pipeline.config.Config") -> int:
    from pipeline.register.stage import run

    c = cfg.register
    if args.point_to_point:
        c.method = "point_to_point"
    if args.rigid:
        c.estimate_scale = False
    if args.init_tolerance is not None:
        from pipeline.register.stage import parse_tolerance

        c.init_tolerance_mm, c.init_tolerance_deg, c.init_tolerance_scale = parse_tolerance(args.init_tolerance)
    res = run(c, cloud=args.cloud, ct_mesh=args.ct, out_dir=args.out, init=args.init, landmarks=args.landmarks,
              cameras=args.cameras, units=args.units)
    return 0 if res.success else 3  # results written; the registration is flagged as failed
