"""The driver: runs any subset of the stages in order, skipping what is already done.

Stages share only files at fixed paths in the run folder (``frames/``, ``sfm/``, ``dense/``,
``ct/``, ``register/``, ``report/``); each stage's fingerprint covers its config section, the
hashes of its external inputs and the fingerprints of the stages it reads from, so a changed
config or input reruns exactly what depends on it.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from pipeline.config import Config, dump_yaml, to_dict
from pipeline.errors import InputError, UserError
from pipeline.io_utils import read_json, write_text
from pipeline.log import get_logger
from pipeline.runfolder import RunFolder, clean_stale_temporaries, fingerprint

log = get_logger(__name__)

STAGES = ("frames", "sfm", "tracker", "dense", "ct", "register", "evaluate", "report")


@dataclass
class Inputs:
    """External inputs of a pipeline run."""

    source: Path | None = None
    """Video file or folder of images."""
    intrinsics: Path | None = None
    """Calibration YAML (see :mod:`pipeline.camera`)."""
    mask: Path | None = None
    """Optional fixed field-of-view mask image."""
    ct: list[Path] = field(default_factory=list)
    """CT mesh file(s) or a CT volume (file, or DICOM folder); empty = no registration."""
    ground_truth: Path | None = None
    """A phantom folder whose ground truth is used to measure accuracy (optional)."""
    tracker: Path | None = None
    """Navigation-tracker pose CSV (optional; see :mod:`pipeline.nav.tracker_io`)."""
    hand_eye: Path | None = None
    """4x4 rigid ``T_sensor_from_camera`` of the tracker's sensor (optional; identity)."""
    ct_from_tracker: Path | None = None
    """4x4 rigid ``T_ct_from_tracker`` (optional; gives the registration a prior)."""
    colmap: Path | None = None
    """An existing COLMAP workspace (``sparse/0`` or a model folder; ``fused.ply`` or
    ``stereo/depth_maps`` where present) in place of the frames and sfm stages."""


@dataclass
class StageSpec:
    name: str
    upstream: tuple[str, ...]
    inputs: Callable[[Inputs], dict[str, Path]]
    section: Callable[[Config], Any]
    required: tuple[str, ...]
    call: Callable[[Config, Inputs, RunFolder, Path], Any]
    enabled: Callable[[Inputs], bool] = lambda inp: True


def _frames(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    from pipeline import frames

    return frames.run(cfg.frames, source=inp.source, intrinsics=inp.intrinsics, mask=inp.mask, out_dir=out)


def _sfm(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    if inp.colmap is not None:  # bring your own COLMAP: its model is the sfm stage's output
        from pipeline.dense.workspace import find_workspace, import_sfm

        return import_sfm(find_workspace(inp.colmap), out)
    from pipeline import sfm

    return sfm.run(cfg.sfm, frames_dir=rf.stage_dir("frames"), out_dir=out)


def _dense(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    from pipeline import dense

    return dense.run(cfg.dense, frames_dir=rf.stage_dir("frames"), sfm_dir=rf.stage_dir("sfm"), out_dir=out,
                     colmap=inp.colmap)


def _ct(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    from pipeline import ct

    source = inp.ct[0] if len(inp.ct) == 1 else list(inp.ct)
    return ct.run(cfg.ct, source=source, out_dir=out)


def _tracker(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    from pipeline.nav.stage import run

    return run(cfg.tracker, frames_dir=rf.stage_dir("frames"), sfm_dir=rf.stage_dir("sfm"), poses=inp.tracker,
               hand_eye=inp.hand_eye, ct_from_tracker=inp.ct_from_tracker, source=inp.source, out_dir=out)


def _register(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    from pipeline import register

    prior = rf.stage_dir("tracker") / "prior.json"  # written only for a trusted tracker with T_ct_from_tracker
    cams = rf.stage_dir("sfm") / "cameras.json"  # SfM camera centres: camera search and free-space checks
    rcfg = cfg.register
    use_prior = inp.tracker is not None and prior.is_file()
    if use_prior:  # the search stays within the tolerance the tracker's stated accuracy gives
        tol = read_json(prior)["tolerance"]
        rcfg = dataclasses.replace(rcfg, init_tolerance_mm=tol["translation_mm"], init_tolerance_deg=tol["rotation_deg"],
                                   init_tolerance_scale=tol["scale_ratio"])
    frags, main_frames = _fragment_inputs(rf, tracker=inp.tracker is not None)
    sfm_info = read_json(rf.stage_dir("sfm") / "sfm.json") if frags else {}
    keyframes = sorted({*sfm_info.get("dropped", {}), *((sfm_info.get("fragments") or [{}])[0].get("frames", []))})
    return register.run(
        rcfg, cloud=rf.stage_dir("dense") / "cloud.ply", ct_mesh=rf.stage_dir("ct") / "ct_mesh.ply", out_dir=out,
        init=prior if use_prior else None,
        cameras=cams if cams.is_file() else None,
        fragments=frags or None, main_frames=main_frames, keyframes=keyframes or None,
    )


def _fragment_inputs(rf: RunFolder, tracker: bool = False):
    """The further SfM fragments (k >= 1) the dense stage listed, with their clouds and cameras
    (and, with a ``tracker``, the prior the tracker stage made for each fragment it fits)."""
    from pipeline.register.stage import FragmentInput

    dense = rf.stage_dir("dense")
    listed = read_json(dense / "dense.json").get("fragments") or [] if (dense / "dense.json").is_file() else []
    out, main_frames = [], 0
    for f in listed:
        if f["path"] == ".":
            main_frames = int(f.get("frames", 0))
            continue
        ok = f.get("status") == "ok"
        prior = rf.stage_dir("tracker") / "fragments" / str(f["id"]) / "prior.json"
        out.append(FragmentInput(int(f["id"]), dense / f["path"] / "cloud.ply" if ok else None,
                                 rf.stage_dir("sfm") / "fragments" / str(f["id"]) / "cameras.json",
                                 int(f.get("frames", 0)), "" if ok else f"dense: {f.get('reason', 'failed')}",
                                 prior=prior if tracker and prior.is_file() else None))
    return out, main_frames


def _evaluate(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    from pipeline import evaluate

    return evaluate.run(run_dir=rf.root, ground_truth=inp.ground_truth, out_dir=out)


def _report(cfg: Config, inp: Inputs, rf: RunFolder, out: Path) -> Any:
    from pipeline import report

    has_ct = bool(inp.ct)
    extra: dict[str, Any] = {"stages": {s: (rf.record(s).summary if rf.record(s) else None) for s in STAGES[:-1]}}
    if inp.ground_truth is not None:
        extra["ground_truth"] = read_json(rf.stage_dir("evaluate") / "evaluate.json")
    surface = rf.stage_dir("dense") / "surface.ply"
    return report.run(
        cfg.report,
        out_dir=out,
        cloud=rf.stage_dir("dense") / "cloud.ply",
        ct_mesh=rf.stage_dir("ct") / "ct_mesh.ply" if has_ct else None,
        registration=rf.stage_dir("register") / "registration.json" if has_ct else None,
        surface=surface if surface.exists() else None,
        cameras=rf.stage_dir("sfm") / "cameras.json",
        extra_metrics=extra,
        run_dirs=_run_dirs(inp, rf),
    )


def _run_dirs(inp: Inputs, rf: RunFolder):
    """Folders the no-CT report reads; with ``--colmap`` the frames are the workspace's images."""
    from pipeline.report.reconstruction import RunDirs

    frames = rf.stage_dir("frames") if rf.stage_dir("frames").is_dir() else None
    if inp.colmap is not None:
        from pipeline.dense.workspace import find_workspace

        images = find_workspace(inp.colmap).images_dir
        frames = images.parent if images is not None else None
    return RunDirs(frames, rf.stage_dir("sfm"), rf.stage_dir("dense") if rf.stage_dir("dense").is_dir() else None)


def _opt(path: Path | None) -> dict[str, Path]:
    return {} if path is None else {"path": path}


SPECS: dict[str, StageSpec] = {
    s.name: s
    for s in (
        StageSpec("frames", (), lambda i: {"source": i.source, "intrinsics": i.intrinsics, **({"mask": i.mask} if i.mask else {})},
                  lambda c: to_dict(c.frames), ("frames.json", "camera.yaml"), _frames, enabled=lambda i: i.colmap is None),
        StageSpec("sfm", ("frames",), lambda i: {"colmap": i.colmap} if i.colmap is not None else {},
                  lambda c: to_dict(c.sfm), ("cameras.json", "sfm.json"), _sfm),
        StageSpec("tracker", ("frames", "sfm"), lambda i: {"poses": i.tracker, "hand_eye": i.hand_eye,
                                                           "ct_from_tracker": i.ct_from_tracker},
                  lambda c: to_dict(c.tracker), ("tracker.json",), _tracker, enabled=lambda i: i.tracker is not None),
        StageSpec("dense", ("frames", "sfm"), lambda i: {}, lambda c: to_dict(c.dense), ("cloud.ply", "dense.json"), _dense),
        StageSpec("ct", (), lambda i: {f"ct{k}": p for k, p in enumerate(i.ct)}, lambda c: to_dict(c.ct),
                  ("ct_mesh.ply", "ct.json"), _ct, enabled=lambda i: bool(i.ct)),
        StageSpec("register", ("dense", "ct", "tracker"), lambda i: {}, lambda c: to_dict(c.register),
                  ("registration.json", "register.json"), _register, enabled=lambda i: bool(i.ct)),
        StageSpec("evaluate", ("sfm", "dense", "ct", "register"), lambda i: {"ground_truth": i.ground_truth},
                  lambda c: {}, ("evaluate.json",), _evaluate, enabled=lambda i: i.ground_truth is not None),
        StageSpec("report", ("sfm", "dense", "ct", "register", "evaluate"), lambda i: {}, lambda c: to_dict(c.report),
                  ("report.html", "metrics.json"), _report),
    )
}


@dataclass
class PipelineResult:
    """What a pipeline run did."""

    run_dir: Path
    ran: list[str]
    skipped: list[str]
    seconds: dict[str, float]
    summaries: dict[str, dict]

    @property
    def report_html(self) -> Path:
        return self.run_dir / "report" / "report.html"


def _check_inputs(inp: Inputs, stages: list[str]) -> None:
    for key, path, hint in (("video or image folder", inp.source, "check the path"),
                            ("intrinsics file", inp.intrinsics, "pass --intrinsics calib.yaml"),
                            ("mask image", inp.mask, "check --mask"),
                            ("ground truth folder", inp.ground_truth, "check --ground-truth (a phantom folder)"),
                            ("tracker file", inp.tracker, "check --tracker poses.csv"),
                            ("hand-eye file", inp.hand_eye, "check --hand-eye T.txt"),
                            ("T_ct_from_tracker file", inp.ct_from_tracker, "check --ct-from-tracker T.txt")):
        if path is not None and not Path(path).exists():
            raise InputError(f"{key} {path} not found; {hint}")
    for path in inp.ct:
        if not Path(path).exists():
            raise InputError(f"CT {path} not found; pass a mesh (STL/PLY/OBJ/VTK) or a volume (NIfTI/NRRD/MHA/DICOM folder)")
    if inp.colmap is not None:
        from pipeline.dense.workspace import check_dense_inputs, find_workspace

        ws = find_workspace(inp.colmap)
        if "dense" in stages:
            check_dense_inputs(ws)
    if "frames" in stages and (inp.source is None or inp.intrinsics is None):
        raise UserError("the frames stage needs a video (or image folder) and --intrinsics calib.yaml")


def run_pipeline(
    cfg: Config,
    inputs: Inputs,
    run_dir: Path,
    *,
    stages: list[str] | None = None,
    force: list[str] | None = None,
    colmap: Path | None = None,
    wait: bool | float | None = None,
) -> PipelineResult:
    """Run ``stages`` (default: all that the inputs enable) in order into ``run_dir``.

    The run folder is locked meanwhile: while another run holds it this raises
    :class:`pipeline.runfolder.RunFolderBusy`, or waits (``wait`` True, or at most ``wait`` seconds;
    None: the process default, the CLI's ``--wait``).

    A stage whose fingerprint matches a finished record is skipped. ``force`` reruns the named
    stages and every enabled stage after them. ``colmap`` (or ``inputs.colmap``) names an existing
    COLMAP workspace that replaces the frames and sfm stages.
    """
    if colmap is not None:
        inputs = dataclasses.replace(inputs, colmap=Path(colmap))
    wanted = [s for s in (stages or STAGES) if SPECS[s].enabled(inputs)]
    unknown = [s for s in (force or []) if s not in STAGES]
    if unknown:
        raise UserError(f"--force {unknown[0]}: unknown stage; stages are {', '.join(STAGES)}")
    _check_inputs(inputs, wanted)
    rf = RunFolder(run_dir)
    with rf.locked(wait=wait):  # one run per run folder at a time (a second refuses or waits)
        return _run_locked(cfg, inputs, rf, wanted, force)


def _run_locked(cfg: Config, inputs: Inputs, rf: RunFolder, wanted: list[str], force: list[str] | None) -> PipelineResult:
    clean_stale_temporaries(rf.root)
    rf.save_config(dump_yaml(cfg))
    forced: set[str] = set()
    if force:
        first = min(STAGES.index(s) for s in force)
        forced = set(STAGES[first:])
    fps: dict[str, str] = {}
    ran, skipped, seconds, summaries = [], [], {}, {}
    log.info("run folder %s: stages %s", rf.root, " -> ".join(wanted))
    for name in STAGES:
        spec = SPECS[name]
        if not spec.enabled(inputs):
            continue
        ext = {k: rf.hash_input(f"{name}.{k}", p) for k, p in spec.inputs(inputs).items() if p is not None}
        up = {u: fps[u] for u in spec.upstream if u in fps}
        fp = fingerprint(spec.section(cfg), ext, up)
        fps[name] = fp
        if name not in wanted:
            continue
        if name not in forced and rf.is_done(name, fp, spec.required):
            log.info("%-8s up to date, skipped", name)
            skipped.append(name)
            summaries[name] = rf.record(name).summary or {}
            continue
        for u in spec.upstream:
            if SPECS[u].enabled(inputs) and not rf.is_done(u, fps[u], SPECS[u].required):
                raise UserError(f"stage {name} needs stage {u} finished first in {rf.root}; run it (or the whole pipeline)")
        log.info("%-8s running", name)
        t0 = time.perf_counter()
        with rf.stage(name, fp) as ctx:
            spec.call(cfg, inputs, rf, ctx.tmp_dir)
            summary_file = ctx.tmp_dir / f"{name}.json"
            if summary_file.exists():
                # the stage ran in a temporary folder that is about to become its folder: make the
                # paths its summary names point at where the files will be
                text = summary_file.read_text(encoding="utf-8").replace(str(ctx.tmp_dir), str(rf.stage_dir(name)))
                write_text(summary_file, text)
                ctx.summary = json.loads(text)
            else:
                ctx.summary = {}
        seconds[name] = time.perf_counter() - t0
        summaries[name] = ctx.summary
        ran.append(name)
        log.info("%-8s done in %.1f s", name, seconds[name])
    return PipelineResult(rf.root, ran, skipped, seconds, summaries)
