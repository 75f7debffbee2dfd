"""``endorecon report`` (earlier name ``errormap``): error maps, statistics, plots and report.html of a reconstruction."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    import pipeline.config

HELP = "error maps of a cloud against a CT mesh, statistics, plots and report.html"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("cloud", type=Path, metavar="CLOUD",
                   help="dense cloud PLY (SfM units, or CT mm without --registration)")
    p.add_argument("--ct", type=Path, default=None, metavar="CT_MESH",
                   help="CT mesh: ct_mesh.ply of the ct stage, or any STL/PLY/OBJ/OFF/VTK/VTP (.gz ok) whose "
                        "normals or winding face the lumen (without it: a report of the reconstruction alone)")
    p.add_argument("--units", default="mm", choices=["mm", "cm", "m"], help="units of the CT mesh (default mm)")
    p.add_argument("--registration", type=Path, default=None, help="registration.json with T_ct_from_cloud")
    p.add_argument("--surface", type=Path, default=None, metavar="S", help="surface mesh PLY (SfM units)")
    p.add_argument("--cameras", type=Path, default=None, metavar="C", help="cameras.json (SfM units)")
    p.add_argument("--max-distance", type=float, default=None, metavar="MM",
                   help="cap of coverage distances and colour scales in mm (report.max_distance_mm)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")


def main(args: argparse.Namespace, cfg: "pipeline.config.Config") -> int:
    import sys

    from pipeline.report.stage import run

    rcfg = cfg.report
    if args.max_distance is not None:
        if not args.max_distance > 0:
            from pipeline.errors import ConfigError

            raise ConfigError(f"--max-distance must be > 0 mm, got {args.max_distance}")
        rcfg.max_distance_mm = float(args.max_distance)
    res = run(rcfg, out_dir=args.out, cloud=args.cloud, ct_mesh=args.ct, registration=args.registration,
              surface=args.surface, cameras=args.cameras, units=args.units)
    if res.mode == "ct":
        line = (f"RMS {res.rms_mm:.3f} mm, median {res.median_mm:.3f} mm, p95 {res.p95_mm:.3f} mm, "
                f"inliers {100 * res.inlier_fraction:.1f} %, coverage {res.coverage_percent:.1f} %")
    else:
        line = "reconstruction only (no --ct)"
    sys.stdout.write(f"{line}\nreport: {res.report_html}\n")
    return 0
