"""``endorecon run``: the whole pipeline on a video, optionally registered to a CT."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "run frames -> sfm -> dense -> ct -> register -> report on a video (or image folder)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", type=Path, nargs="?", metavar="VIDEO_OR_FOLDER",
                   help="endoscope video (mp4/avi/mkv) or a folder of images (not with --colmap)")
    p.add_argument("--intrinsics", type=Path, metavar="calib.yaml", help="camera calibration YAML (required without --colmap)")
    p.add_argument("--colmap", type=Path, metavar="DIR",
                   help="start from an existing COLMAP workspace instead of the video: sparse/0 (or a model folder), "
                        "and its fused.ply or stereo/depth_maps where present")
    p.add_argument("--ct", type=Path, action="append", default=[], metavar="CT",
                   help="CT mesh (STL/PLY/OBJ/VTK) or volume (NIfTI/NRRD/MHA/DICOM folder); repeat to merge meshes; "
                        "omit to stop after the reconstruction")
    p.add_argument("--units", choices=("mm", "cm", "m"), help="units of a CT mesh (default: ct.units, mm)")
    p.add_argument("--mask", type=Path, help="fixed field-of-view mask image (white = valid)")
    p.add_argument("--ground-truth", type=Path, metavar="PHANTOM_DIR", help="phantom folder: measure accuracy against its ground truth")
    p.add_argument("--out", type=Path, required=True, metavar="runs/NAME", help="run folder (created; a rerun resumes)")
    p.add_argument("--tracker", type=Path, metavar="poses.csv",
                   help="navigation-tracker poses of the endoscope (CSV: frame or time_s, x y z qw qx qy qz or m00..m33; "
                        "default: tracker.poses_file): metric scale, and with --ct-from-tracker a registration prior")
    p.add_argument("--hand-eye", type=Path, metavar="T.txt", help="4x4 rigid T_sensor_from_camera (default: tracker.hand_eye_file)")
    p.add_argument("--ct-from-tracker", type=Path, metavar="T.txt",
                   help="4x4 rigid T_ct_from_tracker, e.g. from fiducials (default: tracker.ct_from_tracker_file)")
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="rerun STAGE and what follows (repeatable)")


def with_tracker(inputs, args: argparse.Namespace, cfg):
    """``inputs`` with the tracker files of the command line, else of the ``tracker`` config section."""
    import dataclasses

    def pick(flag: str, key: str) -> Path | None:
        value = getattr(args, flag, None) or getattr(cfg.tracker, key)
        return Path(value) if value else None

    tracker = pick("tracker", "poses_file")
    if tracker is None:
        return inputs
    from pipeline.nav.stage import check_files

    hand_eye, ct_from_tracker = pick("hand_eye", "hand_eye_file"), pick("ct_from_tracker", "ct_from_tracker_file")
    check_files(cfg.tracker, tracker, hand_eye, ct_from_tracker, inputs.source)  # fail now, not after SfM
    return dataclasses.replace(inputs, tracker=tracker, hand_eye=hand_eye, ct_from_tracker=ct_from_tracker)


def main(args: argparse.Namespace, cfg) -> int:
    from pipeline.cli.common import summarise
    from pipeline.log import get_logger
    from pipeline.orchestrate import Inputs, run_pipeline

    log = get_logger("pipeline.run")
    if args.units:
        from pipeline.config import apply_overrides

        cfg = apply_overrides(cfg, [f"ct.units={args.units}"])
    if args.colmap is None and (args.source is None or args.intrinsics is None):
        from pipeline.errors import UserError

        raise UserError("give a video (or image folder) and --intrinsics calib.yaml, or --colmap DIR")
    if args.colmap is not None and args.source is not None:
        from pipeline.errors import UserError

        raise UserError(f"--colmap {args.colmap} replaces the video {args.source}: give one of them")
    inputs = Inputs(source=args.source, intrinsics=args.intrinsics, mask=args.mask, ct=list(args.ct),
                    ground_truth=args.ground_truth, colmap=args.colmap)
    inputs = with_tracker(inputs, args, cfg)
    result = run_pipeline(cfg, inputs, args.out, force=args.force)
    summarise(result, log)
    rg = result.summaries.get("register") or {}
    if rg.get("success", False) and (result.run_dir / "sfm" / "cameras.json").is_file():
        from pipeline.export.slicer import write_trajectory  # the camera path in the CT frame, for any other tool

        log.info("camera path in the CT frame: %s", write_trajectory(result.run_dir)[0])
    if args.ct and not rg.get("success", False):
        log.error("registration failed (%s); the report shows the unregistered result", rg.get("failure_reason", "see registration.json"))
        return 3
    return 0
