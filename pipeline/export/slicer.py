"""3D Slicer export of a run: the registration as an ITK transform, models in LPS, the camera path.

Frames. Slicer's world is RAS, but it reads and writes files in LPS (the ITK/DICOM patient frame),
and so do the files written here:

- the CT frame of a run is the frame of ``ct/ct_mesh.ply``: for a CT *volume* that is the volume's
  ITK physical frame, i.e. LPS millimetres; a CT *mesh* keeps its file's coordinates, which are LPS
  when Slicer >= 4.11 saved it (its default) and RAS for older files: ``ct_space='RAS'`` says so
  and every output is converted (x, y negated);
- the SfM/cloud frame has no anatomical meaning; Slicer reads the unaligned cloud's coordinates
  as LPS like any other model file, and the transform below maps them into the CT.

The transform file. An ITK transform file holds the transform that maps points of the *fixed*
space to the *moving* space (what image resampling needs); Slicer reads such a file as the
transform "from parent" and applies its inverse to the nodes placed under it. So
``cloud_to_ct.h5`` stores ``T_cloud_from_ct`` (LPS), and in Slicer, dragging
``cloud_unaligned.vtp`` under it puts the cloud where ``T_ct_from_cloud`` puts it: onto the CT.
In SimpleITK: ``sitk.ReadTransform(f).GetInverse().TransformPoint(p_cloud)`` is the CT point.
"""

from __future__ import annotations

import csv
import io
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError, UserError
from pipeline.geometry import apply, decompose_similarity, invert
from pipeline.io_utils import read_json, write_json, write_text
from pipeline.log import get_logger

log = get_logger(__name__)

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                  "Schema/markups-schema-v1.0.3.json#")
#: T_lps_from_ras = T_ras_from_lps: negate x and y
LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass
class SlicerExport:
    """Files written by :func:`export_slicer`."""

    out_dir: Path
    transform: Path
    T_lps_from_cloud: np.ndarray
    """4x4 similarity: cloud coordinates -> CT LPS mm."""
    models: dict[str, Path] = field(default_factory=dict)
    markups: Path | None = None
    trajectory_csv: Path | None = None
    trajectory_json: Path | None = None
    """``T_ct_from_camera`` per frame in the run folder (CT frame of the run)."""
    readme: Path | None = None


def read_vtp_polydata(path: Path) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """Points, triangles (None for a vertex cloud) and point arrays of a VTP written by
    :func:`pipeline.report.vtk.write_vtp_polydata` (inline binary or ascii, uncompressed)."""
    from pipeline.io.vtk_xml import decode_data_array

    try:
        root = ET.fromstring(Path(path).read_bytes())
    except (OSError, ET.ParseError) as exc:
        raise InputError(f"{path} is not a readable VTP file ({exc}); rerun the report stage") from exc
    header = "<u8" if root.get("header_type") == "UInt64" else "<u4"
    piece = root.find("./PolyData/Piece")
    if piece is None:
        raise InputError(f"{path} has no PolyData/Piece; rerun the report stage")
    pts = decode_data_array(piece.find("./Points/DataArray"), None, header).astype(np.float64).reshape(-1, 3)
    faces = None
    polys = piece.find("./Polys")
    if polys is not None and int(piece.get("NumberOfPolys", "0")) > 0:
        arr = {a.get("Name"): a for a in polys.findall("DataArray")}
        conn = decode_data_array(arr["connectivity"], None, header).astype(np.int64)
        offs = decode_data_array(arr["offsets"], None, header).astype(np.int64)
        if not np.array_equal(np.diff(np.concatenate([[0], offs])), np.full(len(offs), 3)):
            raise InputError(f"{path}: only triangle meshes are exported")
        faces = conn.reshape(-1, 3)
    data: dict[str, np.ndarray] = {}
    pd = piece.find("./PointData")
    for a in (pd.findall("DataArray") if pd is not None else []):
        comps = int(a.get("NumberOfComponents", "1"))
        v = decode_data_array(a, None, header).astype(np.float64)
        data[a.get("Name")] = v.reshape(-1, comps) if comps > 1 else v
    return pts, faces, data


def _registration(run_dir: Path) -> tuple[np.ndarray, str]:
    """``T_ct_from_cloud`` of the run and where it came from."""
    reg_file = run_dir / "register" / "registration.json"
    prior = run_dir / "tracker" / "prior.json"
    if reg_file.is_file():
        reg = read_json(reg_file)
        if reg.get("success", False):
            return np.asarray(reg["T_ct_from_cloud"], np.float64).reshape(4, 4), f"registration {reg_file}"
        if not prior.is_file():
            raise UserError(f"the registration in {reg_file} failed ({reg.get('failure_reason', 'see the file')}); "
                            "nothing to export in the CT frame: fix the registration (e.g. --tracker with --ct-from-tracker)")
    if prior.is_file():
        log.warning("no successful registration in %s: exporting with the tracker's T_ct_from_cloud (%s)", run_dir, prior)
        return np.asarray(read_json(prior)["T_ct_from_cloud"], np.float64).reshape(4, 4), f"tracker prior {prior}"
    raise UserError(f"{run_dir} has no registration ({reg_file} not found); run the pipeline with --ct first")


def write_itk_transform(path: Path, T_fixed_to_moving: np.ndarray) -> Path:
    """Write a 4x4 affine as an ITK ``AffineTransform_double_3_3`` file (.h5 or .tfm) mapping fixed -> moving."""
    import SimpleITK as sitk

    from pipeline.io_utils import atomic_path

    T = np.asarray(T_fixed_to_moving, np.float64)
    tx = sitk.AffineTransform(3)
    tx.SetMatrix([float(v) for v in T[:3, :3].reshape(-1)])  # row-major
    tx.SetTranslation([float(v) for v in T[:3, 3]])
    tx.SetCenter((0.0, 0.0, 0.0))
    with atomic_path(path) as tmp:  # the temporary name keeps the suffix, by which ITK picks the format
        sitk.WriteTransform(tx, str(tmp))
    return Path(path)


def camera_trajectory(run_dir: Path, T_ct_from_cloud: np.ndarray) -> list[dict]:
    """Per registered keyframe: name, source index, rigid ``T_ct_from_camera`` (mm)."""
    cams = read_json(run_dir / "sfm" / "cameras.json")
    frames_json = run_dir / "frames" / "frames.json"
    index = {}
    if frames_json.is_file():
        index = {str(r["name"]): int(r["source_index"]) for r in read_json(frames_json).get("frames", [])
                 if isinstance(r, dict) and "source_index" in r}
    _, R_ct_from_cloud, _ = decompose_similarity(T_ct_from_cloud)
    out = []
    for im in sorted(cams["images"], key=lambda im: (index.get(Path(im["name"]).stem, 0), im["name"])):
        cfw = np.asarray(im["cam_from_world"], np.float64).reshape(4, 4)
        T = np.eye(4)
        # rigid: the camera's axes rotated into the CT; its centre mapped by the similarity (mm)
        T[:3, :3] = R_ct_from_cloud @ cfw[:3, :3].T
        T[:3, 3] = apply(T_ct_from_cloud, (-cfw[:3, :3].T @ cfw[:3, 3])[None])[0]
        stem = Path(im["name"]).stem
        out.append({"name": stem, "source_index": index.get(stem), "T_ct_from_camera": T})
    return out


def write_trajectory(run_dir: str | Path, T_ct_from_cloud: np.ndarray | None = None, *, source: str = "",
                     ct_space: str = "") -> tuple[Path, list[dict]]:
    """Write ``RUN/trajectory/T_ct_from_camera.json`` (every registered keyframe's rigid camera pose in
    the run's CT frame, mm); ``T_ct_from_cloud`` defaults to the run's registration."""
    run_dir = Path(run_dir)
    if T_ct_from_cloud is None:
        T_ct_from_cloud, source = _registration(run_dir)
    traj = camera_trajectory(run_dir, T_ct_from_cloud)
    path = write_json(run_dir / "trajectory" / "T_ct_from_camera.json", {
        "convention": "T_ct_from_camera maps OpenCV camera coordinates (x right, y down, z forward, mm) to the "
                      "run's CT frame (that of ct/ct_mesh.ply); rigid; 4x4 row-major",
        "source": source, "ct_space": ct_space or "the run's CT frame",
        "frames": traj,
    })
    return path, traj


def markups_curve(name: str, positions_lps: np.ndarray, orientations_lps: np.ndarray, labels: list[str],
                  descriptions: list[str]) -> dict:
    """A Slicer markups JSON (schema v1.0.3) holding one open curve through the given points (LPS, mm).

    ``orientation`` of a control point: the 3x3 matrix whose columns are the camera's x, y, z
    axes in LPS, written row-major (9 values).
    """
    points = []
    for i, (p, R, lab, desc) in enumerate(zip(positions_lps, orientations_lps, labels, descriptions), start=1):
        points.append({
            "id": str(i), "label": lab, "description": desc, "associatedNodeID": "",
            "position": [float(v) for v in p], "orientation": [float(v) for v in np.asarray(R).reshape(-1)],
            "selected": True, "locked": True, "visibility": True, "positionStatus": "defined",
        })
    return {
        "@schema": MARKUPS_SCHEMA,
        "markups": [{
            "type": "Curve",
            "name": name,
            "coordinateSystem": "LPS",
            "coordinateUnits": "mm",
            "locked": True,
            "fixedNumberOfControlPoints": False,
            "labelFormat": "%N-%d",
            "lastUsedControlPointNumber": len(points),
            "controlPoints": points,
            "measurements": [],
            "display": {"visibility": True, "opacity": 1.0, "color": [1.0, 0.85, 0.1], "selectedColor": [1.0, 0.85, 0.1],
                        "glyphType": "Sphere3D", "glyphScale": 1.0, "glyphSize": 1.0, "useGlyphScale": True,
                        "pointLabelsVisibility": False, "lineThickness": 0.3},
        }],
    }


def _readme(res: SlicerExport, source: str, ct_space: str, ct_hint: str) -> str:
    lines = [
        "endorecon -> 3D Slicer",
        "======================",
        "",
        f"Registration: {source}. All files are in LPS millimetres (Slicer's file convention); the run's CT",
        f"frame was taken as {ct_space} ({ct_hint}).",
        "",
        "Drag into Slicer (File > Add Data, or drop on the window):",
        "  1. your CT volume (the one given to `endorecon run --ct`).",
    ]
    k = 2
    for name, what in (("ct_errormap.vtp", "the CT airway surface with coverage_distance_mm, covered, signed_error_mm"),
                       ("aligned_cloud.vtp", "the reconstruction in the CT, scalars distance_mm (signed, >0 lumen side) ..."),
                       ("aligned_surface.vtp", "the reconstructed surface in the CT, scalar distance_mm")):
        if name in {p.name for p in res.models.values()}:
            lines.append(f"  {k}. {name}: {what}; colour it by a scalar in Models > Display > Scalars.")
            k += 1
    if res.markups is not None:
        lines.append(f"  {k}. {res.markups.name}: the camera path in the CT as a curve, one control point per")
        lines.append("     registered keyframe (label = frame name; orientation = camera axes x right, y down, z forward).")
        k += 1
    lines += [
        "",
        "The registration as a transform: cloud_to_ct.h5 (ITK AffineTransform, LPS).",
        "  Load it together with cloud_unaligned.vtp and, in the Data module, drag cloud_unaligned under",
        "  the transform: it lands on aligned_cloud.vtp. ITK files store the fixed->moving transform",
        "  (here CT -> cloud, T_cloud_from_ct) and Slicer applies its inverse (T_ct_from_cloud) to what is",
        "  under it, so do not invert it. In SimpleITK: ReadTransform(f).GetInverse() maps cloud -> CT.",
        "",
        "trajectory.csv: frame, source_index, x_lps_mm, y_lps_mm, z_lps_mm, qw, qx, qy, qz (camera-to-CT",
        "rotation, LPS, scalar first). The run folder's trajectory/T_ct_from_camera.json holds the same",
        "poses as 4x4 matrices in the run's CT frame.",
        "",
    ]
    return "\n".join(lines)


def _write_models(run_dir: Path, out_dir: Path, T_lps_from_ct: np.ndarray) -> dict[str, Path]:
    """The report's error map, aligned cloud and surface in LPS mm, and the unaligned dense cloud,
    as VTP models in ``out_dir``; a missing report file is a warning. Returns name -> path."""
    from pipeline.io.ply import read_ply
    from pipeline.report.vtk import write_vtp_polydata

    models: dict[str, Path] = {}
    rep = run_dir / "report"
    to_lps = lambda v: apply(T_lps_from_ct, v)  # noqa: E731
    for name in ("ct_errormap.vtp", "aligned_cloud.vtp"):
        src = rep / name
        if not src.is_file():
            log.warning("%s not found; run the report stage for the %s model", src, name)
            continue
        pts, faces, data = read_vtp_polydata(src)
        normals = data.pop("Normals", None)
        if normals is not None:
            normals = normals @ T_lps_from_ct[:3, :3].T
        models[name] = write_vtp_polydata(out_dir / name, to_lps(pts), faces, normals=normals,
                                          point_scalars={k: v for k, v in data.items() if v.ndim == 1})
    surf = rep / "aligned_surface.ply"
    if surf.is_file():
        s = read_ply(surf)
        n = None if s.normals is None else s.normals @ T_lps_from_ct[:3, :3].T
        scalars = dict(s.scalars)
        if "distance_mm" in scalars:  # the active scalar first
            scalars = {"distance_mm": scalars.pop("distance_mm"), **scalars}
        models["aligned_surface.vtp"] = write_vtp_polydata(out_dir / "aligned_surface.vtp", to_lps(s.vertices), s.faces,
                                                           normals=n, point_scalars=scalars)
    cloud = run_dir / "dense" / "cloud.ply"
    if cloud.is_file():
        c = read_ply(cloud)
        models["cloud_unaligned.vtp"] = write_vtp_polydata(out_dir / "cloud_unaligned.vtp", c.vertices, None,
                                                           normals=c.normals, point_scalars=dict(c.scalars))
    return models


def _write_trajectory_csv(path: Path, traj: list[dict], T_lps_from_camera: np.ndarray) -> Path:
    """``trajectory.csv``: per keyframe its camera centre (LPS mm) and orientation quaternion."""
    from scipy.spatial.transform import Rotation

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "source_index", "x_lps_mm", "y_lps_mm", "z_lps_mm", "qw", "qx", "qy", "qz"])
    if len(T_lps_from_camera):
        # R_lps_from_camera (diag(-1, -1, 1) is a rotation, so a RAS CT still gives a rotation)
        q = Rotation.from_matrix(T_lps_from_camera[:, :3, :3]).as_quat()
        for f, T, qq in zip(traj, T_lps_from_camera, q):
            w.writerow([f["name"], "" if f["source_index"] is None else f["source_index"],
                        *(f"{v:.6f}" for v in T[:3, 3]), *(f"{v:.9f}" for v in (qq[3], qq[0], qq[1], qq[2]))])
    return write_text(path, buf.getvalue())


def export_slicer(run_dir: str | Path, out_dir: str | Path, *, ct_space: str = "auto") -> SlicerExport:
    """Write the Slicer files of a registered run into ``out_dir`` (see the module docstring).

    Args:
        run_dir: a run folder (``endorecon run --ct ...``).
        out_dir: folder to write (created).
        ct_space: 'LPS', 'RAS' or 'auto' (LPS: a volume's physical frame, or a mesh saved by Slicer).

    Raises:
        UserError: no (successful) registration in the run, or a bad ``ct_space``.
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if not run_dir.is_dir():
        raise UserError(f"run folder {run_dir} not found; pass the --out folder of `endorecon run`")
    ct_space = ct_space.upper()
    if ct_space not in ("AUTO", "LPS", "RAS"):
        raise UserError(f"--ct-space {ct_space}: use LPS, RAS or auto")
    ct_json = run_dir / "ct" / "ct.json"
    kind = read_json(ct_json).get("source_kind", "mesh") if ct_json.is_file() else "mesh"
    if ct_space == "AUTO":
        ct_space = "LPS"
        ct_hint = ("the CT volume's ITK physical frame" if kind == "volume" else
                   "a CT mesh: assumed LPS as Slicer >= 4.11 saves meshes; pass --ct-space RAS for an older file")
    else:
        ct_hint = f"stated with --ct-space {ct_space}"
    T_lps_from_ct = LPS_FROM_RAS if ct_space == "RAS" else np.eye(4)
    T_ct_from_cloud, source = _registration(run_dir)
    T_lps_from_cloud = T_lps_from_ct @ T_ct_from_cloud
    out_dir.mkdir(parents=True, exist_ok=True)
    res = SlicerExport(out_dir, write_itk_transform(out_dir / "cloud_to_ct.h5", invert(T_lps_from_cloud)), T_lps_from_cloud)

    res.models.update(_write_models(run_dir, out_dir, T_lps_from_ct))
    if (run_dir / "sfm" / "cameras.json").is_file():
        res.trajectory_json, traj = write_trajectory(run_dir, T_ct_from_cloud, source=source, ct_space=ct_space)
        T_lps = np.array([T_lps_from_ct @ f["T_ct_from_camera"] for f in traj]).reshape(-1, 4, 4)
        names = [f["name"] for f in traj]
        descr = [f"source frame {f['source_index']}" if f["source_index"] is not None else "" for f in traj]
        res.markups = write_json(out_dir / "trajectory.mrk.json",
                                 markups_curve("endoscope path", T_lps[:, :3, 3], T_lps[:, :3, :3], names, descr))
        res.trajectory_csv = _write_trajectory_csv(out_dir / "trajectory.csv", traj, T_lps)
    res.readme = write_text(out_dir / "README.txt", _readme(res, source, ct_space, ct_hint))
    log.info("Slicer export: %d models, transform %s, %s -> %s", len(res.models), res.transform.name,
             "trajectory" if res.markups else "no trajectory", out_dir)
    return res


__all__ = ["SlicerExport", "export_slicer", "write_trajectory", "markups_curve", "read_vtp_polydata", "write_itk_transform",
           "camera_trajectory", "MARKUPS_SCHEMA", "LPS_FROM_RAS"]
