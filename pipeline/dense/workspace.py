"""Bring your own COLMAP: an existing COLMAP workspace in place of the frames and sfm stages.

Accepted layouts (the first model folder found wins):

- a model folder itself (``cameras.bin``/``images.bin``/``points3D.bin``, or the ``.txt`` set);
- a sparse workspace: ``DIR/sparse/0`` (or ``DIR/sparse/<k>``: the model with most images);
- a dense workspace of ``colmap image_undistorter``: ``DIR/sparse`` (undistorted PINHOLE model),
  ``DIR/images``, and where COLMAP's MVS ran, ``DIR/stereo/depth_maps/*.{geometric,photometric}.bin``
  and ``DIR/fused.ply``.

The dense stage then uses, in this order of preference: ``fused.ply`` (cleaned and meshed like our
own cloud), the depth maps (fused with the dense stage's consistency check), or the images (the
torch plane sweep; a distorted camera is undistorted first with ``pycolmap.undistort_images``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.dense.colmap_io import is_model_dir
from pipeline.errors import InputError
from pipeline.io_utils import atomic_dir, atomic_path, write_json
from pipeline.log import get_logger

log = get_logger(__name__)

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass
class ColmapWorkspace:
    """What an existing COLMAP workspace offers."""

    root: Path
    model_dir: Path
    """COLMAP model folder (binary or text)."""
    images_dir: Path | None = None
    """Folder holding the model's images by name (``images/``), if present."""
    fused_ply: Path | None = None
    """COLMAP's fused dense cloud, if present."""
    depth_dir: Path | None = None
    """``stereo/depth_maps`` holding ``<image name>.<depth_kind>.bin``, if present."""
    depth_kind: str | None = None
    """'geometric' (preferred) or 'photometric'."""


def _num_images(d: Path) -> int:
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(d)).num_reg_images()
    except Exception:  # an unreadable model is ranked last, read_model reports it
        return -1


def find_workspace(path: str | Path) -> ColmapWorkspace:
    """Locate the model, images, fused cloud and depth maps of a COLMAP workspace.

    Raises:
        InputError: ``path`` is not a folder or holds no COLMAP model (the message names it).
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"COLMAP workspace {root} not found (or not a folder); pass the folder that holds sparse/")
    if is_model_dir(root):
        model = root
    elif is_model_dir(root / "sparse" / "0"):
        model = root / "sparse" / "0"
    elif is_model_dir(root / "sparse"):
        model = root / "sparse"
    else:
        subs = sorted(d for d in (root / "sparse").glob("*") if is_model_dir(d)) if (root / "sparse").is_dir() else []
        if not subs:
            raise InputError(
                f"COLMAP workspace {root}: no model found (expected sparse/0/, sparse/ or the folder itself holding "
                "cameras, images and points3D .bin/.txt); pass a COLMAP workspace or model folder")
        model = max(subs, key=_num_images)
    # images next to the model: <root>/images, or <model>/../../images for sparse/0
    images = next((d for d in (root / "images", model.parent / "images", model.parent.parent / "images") if d.is_dir()), None)
    fused = root / "fused.ply"
    depth_dir = root / "stereo" / "depth_maps"
    kind = None
    if depth_dir.is_dir():
        for k in ("geometric", "photometric"):
            if any(depth_dir.glob(f"*.{k}.bin")):
                kind = k
                break
    return ColmapWorkspace(root=root, model_dir=model, images_dir=images,
                           fused_ply=fused if fused.is_file() and fused.stat().st_size > 0 else None,
                           depth_dir=depth_dir if kind else None, depth_kind=kind)


def read_model(ws: ColmapWorkspace):
    """The workspace's ``pycolmap.Reconstruction`` (InputError when unreadable or empty)."""
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(ws.model_dir))
    except Exception as exc:
        raise InputError(f"COLMAP model {ws.model_dir} is unreadable ({exc}); check the files or re-export the model") from None
    if rec.num_reg_images() < 2:
        raise InputError(f"COLMAP model {ws.model_dir} has {rec.num_reg_images()} registered image(s); at least 2 needed")
    return rec


def import_sfm(ws: ColmapWorkspace, out_dir: Path) -> dict:
    """Write the sfm stage's outputs (``model/``, ``cameras.json``, ``sparse.ply``, ``sfm.json``) from ``ws``.

    Returns the ``sfm.json`` summary. Image names keep their extension in the model; the
    ``name`` of ``cameras.json`` is the stem, as the sfm stage writes it.
    """
    from pipeline.sfm.stage import pose_matrix

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = read_model(ws)
    images = []
    for i in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        img = rec.image(i)
        T = pose_matrix(img.cam_from_world())
        images.append({"name": Path(img.name).stem, "cam_from_world": T.tolist(),
                       "center": (-T[:3, :3].T @ T[:3, 3]).tolist()})
    total = rec.num_images()
    registered = len(images)
    with atomic_dir(out_dir / "model") as tmp:
        rec.write_binary(str(tmp))
    write_json(out_dir / "cameras.json", {"images": images, "registered": registered, "total": total,
                                          "dropped": {}, "units": "sfm (arbitrary scale)"})
    with atomic_path(out_dir / "sparse.ply") as tmp:
        rec.export_PLY(str(tmp))
    cams = {c.model_name for c in rec.cameras.values()}
    summary = {
        "source": "colmap_workspace",
        "colmap_workspace": str(ws.root),
        "colmap_model": str(ws.model_dir),
        "registered": registered,
        "total": total,
        "registered_fraction": registered / max(1, total),
        "num_models": 1,
        "model_sizes": [registered],
        "num_points3D": rec.num_points3D(),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "camera_models": sorted(cams),
        "dense_input": "fused.ply" if ws.fused_ply else (f"stereo/depth_maps ({ws.depth_kind})" if ws.depth_dir
                                                        else ("images" if ws.images_dir else None)),
    }
    write_json(out_dir / "sfm.json", summary)
    log.info("sfm: imported COLMAP model %s: %d of %d images registered, %d points", ws.model_dir, registered, total,
             rec.num_points3D())
    return summary


def check_dense_inputs(ws: ColmapWorkspace) -> None:
    """InputError when the workspace offers nothing the dense stage can use."""
    if ws.fused_ply is None and ws.depth_dir is None and ws.images_dir is None:
        raise InputError(
            f"COLMAP workspace {ws.root}: no fused.ply, no stereo/depth_maps and no images/ folder; the dense stage "
            "needs one of them (put the model's images in images/)")


def missing_images(ws: ColmapWorkspace, rec) -> list[str]:
    """Names of the model's registered images missing from ``ws.images_dir``."""
    assert ws.images_dir is not None
    return [rec.image(i).name for i in rec.reg_image_ids() if not (ws.images_dir / rec.image(i).name).is_file()]


def depth_map_path(ws: ColmapWorkspace, image_name: str) -> Path:
    assert ws.depth_dir is not None
    return ws.depth_dir / f"{image_name}.{ws.depth_kind}.bin"


def is_pinhole(rec) -> bool:
    """Whether every camera of ``rec`` needs no undistortion (:func:`~pipeline.dense.views.is_pinhole_camera`)."""
    from pipeline.dense.views import is_pinhole_camera

    return all(is_pinhole_camera(c) for c in rec.cameras.values())


def undistorted(ws: ColmapWorkspace, rec, work: Path) -> ColmapWorkspace:
    """A PINHOLE copy of a distorted sparse workspace (``pycolmap.undistort_images``, CPU)."""
    import pycolmap

    if ws.images_dir is None:
        raise InputError(f"COLMAP workspace {ws.root}: the camera is distorted and there is no images/ folder to undistort")
    log.info("dense: undistorting the workspace's images (camera %s) into %s",
             ",".join(sorted({c.model_name for c in rec.cameras.values()})), work)
    pycolmap.undistort_images(work, ws.model_dir, ws.images_dir)
    return ColmapWorkspace(root=work, model_dir=work / "sparse", images_dir=work / "images")
