"""``endorecon phantom``: generate the digital endoscopy phantom."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.cli.common import size_arg

if TYPE_CHECKING:  # pragma: no cover
    import pipeline.config

HELP = "generate a digital endoscopy phantom (video, intrinsics, CT volume, CT mesh, ground truth)"

_size = size_arg(16, "320x256")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--mesh", type=Path, action="append", default=None,
                   help="airway surface file (STL, PLY, OBJ, OFF, VTK, VTP, optionally .gz); repeat to merge patches, entry first "
                        "(default: the procedural airway)")
    p.add_argument("--units", choices=["mm", "cm", "m"], default="mm", help="units of --mesh (default mm)")
    p.add_argument("--frames", type=int, default=None, help="number of frames (phantom.endoscope.frames)")
    p.add_argument("--size", type=_size, default=None, metavar="WxH", help="image size, e.g. 320x256")
    p.add_argument("--seed", type=int, default=None, help="random seed (phantom.seed)")
    p.add_argument("--fisheye", action="store_true",
                   help="OpenCV fisheye camera (k1..k4) instead of pinhole; widen it with --set phantom.endoscope.fov_deg=140")
    p.add_argument("--bifurcation", action="store_true", help="procedural airway with one bifurcation")
    p.add_argument("--appearance", choices=["textured", "realistic"], default="textured",
                   help="appearance preset under --config/--set: 'textured' (rich mucosa, the default) or "
                        "'realistic' (calibrated to real sinus video: smooth mucosa, wet highlights, blur, compression)")
    p.add_argument("--anatomy", choices=["airway", "nasal"], default=None,
                   help="procedural anatomy when no --mesh is given: the airway tube (default) or the nasal cavity "
                        "(septum, turbinates, meatus, nasopharynx; configs/phantom-nasal.yaml sets its camera path)")


def apply_overrides(args: argparse.Namespace, cfg) -> None:
    """Map the command-line options onto ``cfg`` (a PhantomConfig), in place."""
    if args.frames is not None:
        cfg.endoscope.frames = args.frames
    if args.size is not None:
        cfg.endoscope.width, cfg.endoscope.height = args.size
    if args.seed is not None:
        cfg.seed = args.seed
    if args.fisheye:
        cfg.endoscope.model = "OPENCV_FISHEYE"
    if getattr(args, "bifurcation", False):
        cfg.airway.bifurcation = True


def main(args: argparse.Namespace, cfg: "pipeline.config.Config") -> int:
    from pipeline.errors import InputError
    from pipeline.phantom.generate import run

    if getattr(args, "appearance", "textured") != "textured":
        # the preset sits under the user's --config and --set, so reload with it as the base
        from pipeline.config import load_config
        from pipeline.phantom.presets import appearance_preset

        cfg = load_config(args.config, args.overrides, base=appearance_preset(args.appearance))
    pcfg = cfg.phantom
    apply_overrides(args, pcfg)
    if getattr(args, "anatomy", None):
        pcfg.anatomy = args.anatomy
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames must be at least 1")
    res = run(pcfg, out_dir=args.out, mesh=args.mesh, mesh_units=args.units)
    from pipeline.log import get_logger

    get_logger(__name__).info("wrote %s (%d frames, %.1f mm path)", res.out_dir, res.n_frames, res.path_length_mm)
    return 0
