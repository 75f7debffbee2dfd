"""Build a phantom folder: rendered endoscope video, intrinsics, CT volume, CT mesh, ground truth."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import Intrinsics, load_intrinsics, save_intrinsics
from pipeline.errors import InputError
from pipeline.io_utils import atomic_dir, atomic_path, read_json, save_npz, write_json
from pipeline.log import get_logger, progress
from pipeline.phantom.anatomy import load_airway_mesh, make_airway
from pipeline.phantom.config import PhantomConfig
from pipeline.phantom.render import Renderer, camera_path, make_intrinsics
from pipeline.phantom.texture import MucosaTexture

log = get_logger(__name__)

FORMAT_VERSION = 1


@dataclass
class PhantomResult:
    """Paths written by :func:`run` and summary numbers."""

    out_dir: Path
    video: Path | None
    frames_dir: Path
    intrinsics: Path
    mask: Path
    ct_volume: Path | None
    ct_mesh: Path
    poses: Path
    depth: Path
    centerline: Path
    summary: Path
    n_frames: int
    path_length_mm: float
    render_fps: float
    n_triangles: int


@dataclass
class GroundTruth:
    """Ground truth of a phantom folder (see :func:`load_ground_truth`)."""

    names: list[str]
    """Frame file names (``00000.png`` ...), in order; relative to ``frames/``."""
    T_ct_from_camera: np.ndarray
    """(N,4,4) float64 camera-to-CT poses (OpenCV camera axes), mm."""
    intrinsics: Intrinsics
    """The phantom's camera."""
    depth_mm: np.ndarray
    """(N,H,W) float32 z-depth along the optical axis, 0 where invalid."""
    valid: np.ndarray
    """(N,H,W) bool: inside the field of view and a wall was hit."""
    ct_mesh_path: Path
    """The true surface (mm, normals into the lumen)."""
    centerline_mm: np.ndarray
    """(M,3) airway centreline from the entry to the deep end, mm."""

    @property
    def camera_centres_mm(self) -> np.ndarray:
        """(N,3) camera centres in the CT frame, mm."""
        return self.T_ct_from_camera[:, :3, 3].copy()


def _anatomy(cfg: PhantomConfig, mesh: list[Path] | None, mesh_units: str):
    """The phantom's surface: the given mesh files, or the procedural airway or nasal cavity, with
    its camera centreline (recomputed through the air when ``path.air_path``)."""
    if mesh:
        airway = load_airway_mesh([Path(m) for m in mesh], mesh_units, cfg=cfg.airway)
    elif cfg.anatomy == "nasal":
        from pipeline.phantom.nasal import make_nasal_cavity

        airway = make_nasal_cavity(cfg.nasal, cfg.seed)
    elif cfg.anatomy == "airway":
        airway = make_airway(cfg.airway, cfg.seed)
    else:
        raise InputError(f"phantom.anatomy {cfg.anatomy!r} unknown; use 'airway' or 'nasal'")
    if cfg.path.air_path:
        from pipeline.phantom.nasal import air_path

        airway.centerline_mm = air_path(airway.vertices_mm, airway.faces, airway.centerline_mm[0],
                                        min_clearance_mm=max(cfg.path.min_clearance_mm, 1.0), voxel_mm=0.6)
    return airway


def _render_frames(cfg: PhantomConfig, renderer: Renderer, poses: np.ndarray, names: list[str], out_dir: Path):
    """Render every pose into ``frames/`` (and ``video.mp4``); returns the depth ``(N,H,W)`` mm,
    validity, exposures and the wall-clock and CPU seconds spent rendering."""
    ecfg = cfg.endoscope
    h, w = ecfg.height, ecfg.width
    depth = np.zeros((ecfg.frames, h, w), np.float32)
    valid = np.zeros((ecfg.frames, h, w), bool)
    exposures = []
    t_render = cpu_render = 0.0
    writer = _VideoWriter(out_dir / "video.mp4", w, h, ecfg.fps, ecfg.video_crf) if cfg.write_video else None
    try:
        with atomic_dir(out_dir / "frames") as fdir:
            for i, T in enumerate(progress(poses, total=len(poses), desc="rendering phantom")):
                t0, c0 = time.perf_counter(), time.process_time()
                fr = renderer.render(T, poses[i - 1] if i > 0 else None)
                t_render += time.perf_counter() - t0
                cpu_render += time.process_time() - c0
                depth[i], valid[i] = fr.depth_mm, fr.valid
                exposures.append(fr.exposure)
                cv2.imwrite(str(fdir / names[i]), cv2.cvtColor(fr.image, cv2.COLOR_RGB2BGR))
                if writer is not None:
                    writer.add(fr.image)
        if writer is not None:
            writer.close()
            writer = None
    finally:
        if writer is not None:
            writer.abort()
    return depth, valid, exposures, t_render, cpu_render


def _write_ct_volume(cfg: PhantomConfig, airway, out_dir: Path) -> tuple[Path, dict]:
    """The phantom's CT volume ``ct.nii.gz`` and its description for ``phantom.json``."""
    from pipeline.phantom.ct_volume import make_ct

    t0 = time.perf_counter()
    vol = make_ct(airway, cfg.ct, cfg.seed)
    ct_path = vol.save(out_dir / "ct.nii.gz")
    ct_info = {"origin_mm": vol.origin_mm.tolist(), "spacing_mm": [vol.voxel_mm] * 3,
               "shape_xyz": list(vol.hu.shape[::-1]), "direction": "identity",
               "iso_hu": -400.0, "seconds": round(time.perf_counter() - t0, 2),
               "convention": "SimpleITK physical coordinates = mesh frame (mm); nibabel RAS negates x, y"}
    return ct_path, ct_info


def run(cfg: PhantomConfig, *, out_dir: Path, mesh: list[Path] | None = None, mesh_units: str = "mm") -> PhantomResult:
    """Generate a phantom into ``out_dir`` (files written atomically; see the README section).

    Args:
        cfg: every parameter (``cfg.seed`` makes it deterministic).
        out_dir: output folder (created).
        mesh: optional surface files (entry first) used instead of the procedural airway.
        mesh_units: units of ``mesh`` ('mm', 'cm', 'm').
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ecfg = cfg.endoscope
    if ecfg.frames < 1:
        raise InputError("phantom needs at least 1 frame (--frames N)")
    airway = _anatomy(cfg, mesh, mesh_units)
    intr = make_intrinsics(ecfg)
    poses = camera_path(airway, cfg.path, ecfg.frames, cfg.seed)
    texture = MucosaTexture(cfg.texture, cfg.seed)
    renderer = Renderer(airway, intr, ecfg, texture, cfg.seed)

    names = [f"{i:05d}.png" for i in range(ecfg.frames)]
    h, w = ecfg.height, ecfg.width
    depth, valid, exposures, t_render, cpu_render = _render_frames(cfg, renderer, poses, names, out_dir)
    render_fps = ecfg.frames / max(t_render, 1e-9)

    intr_path = save_intrinsics(out_dir / "intrinsics.yaml", intr)
    with atomic_path(out_dir / "mask.png") as tmp:
        cv2.imwrite(str(tmp), renderer.mask.astype(np.uint8) * 255)
    ct_mesh = airway.save_ply(out_dir / "ct_mesh.ply")
    gt = out_dir / "ground_truth"
    poses_path = write_json(gt / "poses.json", {
        "units": "mm", "convention": "T_ct_from_camera maps OpenCV camera coordinates (x right, y down, "
        "z forward) to CT coordinates; 4x4 row-major",
        "frames": {n: T.tolist() for n, T in zip(names, poses)},
    })
    from pipeline.phantom.tracker import write_tracker  # a navigation tracker's record of the path: tracker/

    write_tracker(out_dir, poses, ecfg.fps, cfg.seed)
    depth_path = save_npz(gt / "depth.npz", depth_mm=depth, valid=valid)
    with atomic_path(gt / "centerline_mm.npy") as tmp:
        np.save(tmp, airway.centerline_mm)
    ct_path, ct_info = _write_ct_volume(cfg, airway, out_dir) if cfg.write_ct else (None, {})
    centres = poses[:, :3, 3]
    from pipeline.phantom.anatomy import _Closest

    # how close the endoscope came to the wall (a real scope needs room: the nasal path keeps >= 1.5 mm)
    clearance = _Closest(airway.vertices_mm, airway.faces).query(centres)[2]
    path_len = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()) if len(centres) > 1 else 0.0
    summary = {
        "format_version": FORMAT_VERSION,
        "seed": cfg.seed,
        "config": dataclasses.asdict(cfg),
        "mesh": [str(m) for m in mesh] if mesh else None,
        "mesh_resolved": [str(Path(m).resolve()) for m in mesh] if mesh else None,
        "mesh_units": mesh_units if mesh else "mm",
        "anatomy": {"source": airway.source, "n_vertices": len(airway.vertices_mm), "n_triangles": len(airway.faces),
                    "centerline_length_mm": airway.centerline_length_mm,
                    "radius_mm_min_median_max": [float(np.min(airway.radius_mm)), float(np.median(airway.radius_mm)),
                                                 float(np.max(airway.radius_mm))]},
        "intrinsics": intr.to_dict(),
        "frames": len(names),
        "camera_path_length_mm": path_len,
        "valid_fraction_mean": float(valid.mean()),
        "camera_clearance_mm_min_median": [float(clearance.min()), float(np.median(clearance))],
        "exposure": [float(e) for e in exposures],
        "render_fps": render_fps,
        "render_cpu_s_per_frame": cpu_render / ecfg.frames,
        "ct": ct_info,
        "seconds": round(time.perf_counter() - t_start, 2),
    }
    summary_path = write_json(out_dir / "phantom.json", summary)
    log.info("phantom: %d frames %dx%d (%.1f frames/s rendering), path %.1f mm, mesh %d triangles -> %s",
             len(names), w, h, render_fps, path_len, len(airway.faces), out_dir)
    return PhantomResult(out_dir, out_dir / "video.mp4" if cfg.write_video else None, out_dir / "frames", intr_path,
                         out_dir / "mask.png", ct_path, ct_mesh, poses_path, depth_path, gt / "centerline_mm.npy",
                         summary_path, len(names), path_len, render_fps, len(airway.faces))


class _VideoWriter:
    """H.264 MP4 through imageio-ffmpeg, written under a temporary name and renamed on success.

    One encoder thread: x264's bitstream depends on its thread count (which it takes from the
    CPUs it sees), so a threaded encode makes a different video, and different SfM poses, on a
    machine with another core count or CPU quota.

    H.264 with 4:2:0 chroma needs even sizes: an odd width or height gets one black column/row
    (right/bottom) in the video only; ``frames/`` and the ground truth keep the exact size.
    """

    def __init__(self, path: Path, width: int, height: int, fps: float, crf: int = 16):
        import imageio_ffmpeg

        self._pad = (height % 2, width % 2)
        self._ctx = atomic_path(path)
        self._tmp = self._ctx.__enter__()
        self._gen = imageio_ffmpeg.write_frames(
            str(self._tmp), (width + self._pad[1], height + self._pad[0]), fps=fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out="yuv420p",
            quality=None, output_params=["-crf", str(int(crf)), "-preset", "veryfast", "-threads", "1"], macro_block_size=1,
            ffmpeg_log_level="error",
        )
        self._gen.send(None)

    def add(self, rgb: np.ndarray) -> None:
        if any(self._pad):
            rgb = np.pad(rgb, ((0, self._pad[0]), (0, self._pad[1]), (0, 0)))
        self._gen.send(np.ascontiguousarray(rgb))

    def close(self) -> None:
        self._gen.close()
        self._ctx.__exit__(None, None, None)

    def abort(self) -> None:
        try:
            self._gen.close()
        finally:
            err = RuntimeError("phantom rendering aborted")
            try:
                self._ctx.__exit__(type(err), err, None)
            except RuntimeError:
                pass


def load_ground_truth(phantom_dir: str | Path) -> GroundTruth:
    """Read a phantom folder's ground truth; :class:`InputError` naming the missing file."""
    d = Path(phantom_dir)
    poses = read_json(d / "ground_truth" / "poses.json")
    try:
        frames = poses["frames"]
        names = list(frames.keys())
        T = np.array([frames[n] for n in names], np.float64).reshape(-1, 4, 4)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{d / 'ground_truth' / 'poses.json'} is malformed ({exc}); regenerate the phantom") from exc
    intr = load_intrinsics(d / "intrinsics.yaml")
    dpath = d / "ground_truth" / "depth.npz"
    if not dpath.is_file():
        raise InputError(f"{dpath} not found; regenerate the phantom")
    with np.load(dpath) as z:
        depth, valid = z["depth_mm"], z["valid"]
    cpath = d / "ground_truth" / "centerline_mm.npy"
    if not cpath.is_file():
        raise InputError(f"{cpath} not found; regenerate the phantom")
    if len(depth) != len(names):
        raise InputError(f"{dpath}: {len(depth)} depth maps for {len(names)} poses; regenerate the phantom")
    return GroundTruth(names, T, intr, depth, valid, d / "ct_mesh.ply", np.load(cpath))
