"""The demo: a small built-in phantom (video + CT) and the whole pipeline run on it.

``run_demo`` makes the phantom into ``<out>/phantom/`` (skipped on rerun when its config is
unchanged), then runs frames -> sfm -> dense -> ct (from the phantom's CT *volume*) -> register
(from the automatic initialisation) -> evaluate (against the phantom's ground truth) -> report.
The command is ``endorecon demo`` (``pipeline.cli.demo``).
"""

from __future__ import annotations

from pathlib import Path

#: The demo's preset, layered under the user's --config and --set: a small phantom and a fast
#: dense preset so that the whole run takes a few minutes on two cores.
DEMO_PRESET: dict = {
    # a bifurcation and a clearly non-circular, varying cross-section (as real airways have), and a
    # path that ends looking at the carina: a view that only slides down a tube is unobservable,
    # and the registration rightly refuses it (information ratio < register.min_eig_ratio)
    "phantom": {
        "endoscope": {"frames": 40},
        "path": {"start_mm": 40.0},
        "airway": {"bifurcation": True, "ellipticity": 0.25, "bump_amplitude": 0.1, "radius_variation": 0.2},
    },
}


def run_demo(cfg, out: Path, force: list[str] | None = None):
    """Make the phantom (if needed) and run the pipeline on it; returns the PipelineResult."""
    from pipeline import phantom
    from pipeline.config import to_dict
    from pipeline.orchestrate import Inputs, run_pipeline
    from pipeline.runfolder import RunFolder, fingerprint

    rf = RunFolder(out)
    fp = fingerprint(to_dict(cfg.phantom), {}, {})
    required = ("video.mp4", "intrinsics.yaml", "ct.nii.gz", "ct_mesh.ply", "phantom.json")
    if "phantom" in (force or []) or not rf.is_done("phantom", fp, required):
        with rf.stage("phantom", fp) as ctx:
            phantom.run(cfg.phantom, out_dir=ctx.tmp_dir)
    pdir = rf.stage_dir("phantom")
    inputs = Inputs(
        source=pdir / "video.mp4",
        intrinsics=pdir / "intrinsics.yaml",
        mask=pdir / "mask.png" if (pdir / "mask.png").exists() else None,
        ct=[pdir / "ct.nii.gz"],
        ground_truth=pdir,
    )
    return run_pipeline(cfg, inputs, out, force=[f for f in (force or []) if f != "phantom"] or None)
