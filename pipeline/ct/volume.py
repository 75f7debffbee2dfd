"""CT volumes -> airway wall surface in physical millimetres.

Reading: NIfTI, NRRD (also detached headers with a ``data file: name.%d`` slice list, which
ITK refuses when a header mixes ``space`` with ``spacings``), MHA/MHD and DICOM series, all as
SimpleITK images with origin, spacing and direction. Extraction: the air mask (below the HU
threshold), the airway component (seed point, or the largest air region that is not the
outside of the body), marching cubes of the intensity at the threshold restricted to that
component, mapped to physical mm, normals into the air, optional smoothing and decimation.
"""

from __future__ import annotations

import gzip
import re
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.log import get_logger
from pipeline.mesh_utils import decimate

log = get_logger(__name__)

VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd", ".dcm")


def is_volume(path: Path) -> bool:
    """A volume file or a folder (DICOM series)."""
    name = path.name.lower()
    return path.is_dir() or any(name.endswith(s) for s in VOLUME_SUFFIXES)


def read_volume(source: Path):
    """Read a CT volume as a ``SimpleITK.Image`` (float32 values, physical geometry in mm)."""
    import SimpleITK as sitk

    source = Path(source)
    if not source.exists():
        raise InputError(f"CT volume {source} not found; check the path")
    if source.is_dir() or source.name.lower().endswith(".dcm"):
        folder = source if source.is_dir() else source.parent
        reader = sitk.ImageSeriesReader()
        ids = reader.GetGDCMSeriesIDs(str(folder))
        if not ids:
            raise InputError(f"{folder} holds no DICOM series; pass a folder of .dcm slices or a NIfTI/NRRD/MHA file")
        files = max((reader.GetGDCMSeriesFileNames(str(folder), i) for i in ids), key=len)
        reader.SetFileNames(files)
        img = reader.Execute()
    else:
        if source.name.lower().endswith((".nii", ".nii.gz")):
            _check_nifti_complete(source)
        try:
            img = sitk.ReadImage(str(source))
        except RuntimeError as exc:
            if source.suffix.lower() in (".nhdr", ".nrrd"):
                img = _read_nrrd_fallback(source)
            else:
                raise InputError(f"{source} could not be read as a CT volume ({str(exc).splitlines()[-1][:200]})") from exc
    if img.GetDimension() != 3:
        raise InputError(f"{source} is a {img.GetDimension()}-D image; a 3-D CT volume is needed")
    return sitk.Cast(img, sitk.sitkFloat32)


def _check_nifti_complete(path: Path) -> None:
    """InputError when a NIfTI-1 file holds fewer voxel bytes than its header promises.

    ITK reads a truncated file without complaint and leaves the missing voxels at zero, which
    the iso-surface then takes for air; a gzip stream that ends early is caught here too.
    """
    import gzip
    import struct

    try:
        if path.name.lower().endswith(".gz"):
            with gzip.open(path, "rb") as fh:
                head = fh.read(352)
                size = len(head)
                while chunk := fh.read(1 << 24):
                    size += len(chunk)
        else:
            with open(path, "rb") as fh:
                head = fh.read(352)
            size = path.stat().st_size
    except (OSError, EOFError) as exc:  # gzip.BadGzipFile is an OSError
        raise InputError(f"CT volume {path} is truncated or corrupt ({exc}); copy the file again") from exc
    for endian in "<>":
        if len(head) >= 348 and struct.unpack(endian + "i", head[:4])[0] == 348:
            dim = struct.unpack(endian + "8h", head[40:56])
            bitpix = struct.unpack(endian + "h", head[72:74])[0]
            vox_offset = struct.unpack(endian + "f", head[108:112])[0]
            n = int(np.prod([max(int(d), 1) for d in dim[1:1 + max(0, min(int(dim[0]), 7))]]))
            need = int(vox_offset) + n * max(int(bitpix), 8) // 8
            if size < need:
                raise InputError(f"CT volume {path} is truncated: {size} bytes of the {need} its header promises; "
                                 "copy the file again")
            return


_NRRD_TYPES = {
    "short": "i2", "int16": "i2", "signed short": "i2", "ushort": "u2", "unsigned short": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "double": "f8",
    "uchar": "u1", "unsigned char": "u1", "uint8": "u1", "char": "i1", "signed char": "i1", "int8": "i1",
}


def _read_nrrd_fallback(path: Path):
    """Minimal NRRD reader: raw or gzip encoding, attached or detached (incl. slice lists)."""
    import SimpleITK as sitk

    raw = path.read_bytes()
    head_end = raw.find(b"\n\n")
    header = raw[: head_end if head_end >= 0 else len(raw)].decode("latin-1").splitlines()
    if not header or not header[0].startswith("NRRD"):
        raise InputError(f"{path} is not an NRRD file")
    fields = {}
    for line in header[1:]:
        if line.startswith("#") or ":" not in line:
            continue
        k, v = line.split(":", 1)
        fields[k.strip().lower()] = v.strip().lstrip("=").strip()
    try:
        sizes = [int(x) for x in fields["sizes"].split()]
        dtype = np.dtype(_NRRD_TYPES[fields["type"].lower()])
    except KeyError as exc:
        raise InputError(f"{path}: NRRD header lacks or has an unknown {exc}") from exc
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder("<" if fields.get("endian", "little") == "little" else ">")
    enc = fields.get("encoding", "raw").lower()
    if enc not in ("raw", "gzip", "gz"):
        raise InputError(f"{path}: NRRD encoding {enc!r} not supported; convert to NIfTI")
    datafile = fields.get("data file") or fields.get("datafile")
    if datafile is None:
        chunks = [raw[head_end + 2:]]
    else:
        m = re.match(r"(\S*%\S*)\s+(-?\d+)\s+(-?\d+)\s+(-?\d+)", datafile)
        if m:
            fmt, a, b, step = m.group(1), int(m.group(2)), int(m.group(3)), int(m.group(4))
            names = [fmt % i for i in range(a, b + (1 if step > 0 else -1), step)]
        else:
            names = [datafile]
        chunks = []
        for n in names:
            f = path.parent / n
            if not f.is_file():
                raise InputError(f"{path}: data file {f} not found")
            chunks.append(f.read_bytes())
    if enc in ("gzip", "gz"):
        chunks = [gzip.decompress(c) for c in chunks]
    buf = b"".join(chunks)
    count = int(np.prod(sizes))
    if len(buf) < count * dtype.itemsize:
        raise InputError(f"{path}: data holds {len(buf)} bytes, {count * dtype.itemsize} expected")
    arr = np.frombuffer(buf, dtype=dtype, count=count).reshape(sizes[::-1])
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    if "space directions" in fields:
        vecs = [np.array([float(x) for x in v.split(",")]) for v in re.findall(r"\(([^)]*)\)", fields["space directions"])]
        spacing = [float(np.linalg.norm(v)) for v in vecs]
        direction = np.column_stack([v / s for v, s in zip(vecs, spacing)])
    else:
        spacing = [float(x) for x in fields.get("spacings", "1 1 1").split()]
        direction = np.eye(3)
    if "space origin" in fields:
        origin = [float(x) for x in re.findall(r"[-+0-9.eE]+", fields["space origin"])]
    else:
        origin = [0.0, 0.0, 0.0]
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    img.SetDirection(direction.ravel().tolist())
    log.debug("%s read with the built-in NRRD reader", path)
    return img


def _outside_labels(labels: np.ndarray, n: int) -> set[int]:
    """Components touching the volume's border on most of its faces (the outside air)."""
    faces = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
    touch: dict[int, int] = {}
    for f in faces:
        for lab in np.unique(f[f > 0]):
            touch[int(lab)] = touch.get(int(lab), 0) + 1
    # outside air reaches (nearly) every face of the box; a cut trachea reaches one or two
    return {lab for lab, k in touch.items() if k >= 3}


def airway_component(air: np.ndarray, seed_index: tuple[int, int, int] | None, min_voxels: int) -> tuple[np.ndarray, str]:
    """Boolean mask of the airway: the seed's air component, or the largest inner one."""
    from scipy import ndimage

    labels, n = ndimage.label(air)
    if n == 0:
        raise InputError("the CT volume has no voxel below the air threshold")
    if seed_index is not None:
        k, j, i = seed_index  # numpy order (z, y, x)
        lab = labels[k, j, i]
        if lab == 0:
            # nearest air voxel within 3 voxels
            sl = tuple(slice(max(0, c - 3), c + 4) for c in (k, j, i))
            sub = labels[sl]
            if (sub > 0).any():
                lab = int(np.bincount(sub[sub > 0]).argmax())
        if lab == 0:
            raise InputError("the seed point is not in air (no voxel below the threshold near it); pick a point inside the airway")
        return labels == lab, "seed"
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    outside = _outside_labels(labels, n)
    cand = [lab for lab in np.argsort(sizes)[::-1] if sizes[lab] >= min_voxels and lab not in outside]
    best3d = labels == cand[0] if cand else None
    # the airway is often connected to the outside through the nostrils or mouth: inner air
    # per axial slice (air not connected to that slice's border), then 3-D components
    inner = np.zeros_like(air)
    for z in range(air.shape[0]):
        lab2, _ = ndimage.label(air[z])
        border = np.unique(np.concatenate([lab2[0], lab2[-1], lab2[:, 0], lab2[:, -1]]))
        inner[z] = air[z] & ~np.isin(lab2, border)
    lab3, n3 = ndimage.label(inner)
    best2d = None
    if n3:
        s3 = np.bincount(lab3.ravel())
        s3[0] = 0
        if s3.max() >= min_voxels:
            best2d = lab3 == int(s3.argmax())
    if best3d is None and best2d is None:
        raise InputError("no air region inside the body found below the threshold; pass --seed-point x,y,z inside the airway or a different --threshold")
    if best2d is not None and (best3d is None or best2d.sum() > best3d.sum()):
        return best2d, "largest inner air region (per axial slice)"
    return best3d, "largest inner air region"


#: most distinct values a label map holds under ``volume_kind`` 'auto' (a CT has thousands)
MAX_AUTO_LABELS = 16

#: the intensities a label map is given for extraction: lumen air, everything else tissue;
#: the wall is then the iso-surface halfway between (the 0.5 level of the label's mask)
LABEL_AIR, LABEL_TISSUE = -1000.0, 0.0
LABEL_LEVEL = (LABEL_AIR + LABEL_TISSUE) / 2

#: Gaussian smoothing (voxels) of a label map's mask before its wall is extracted
LABEL_SMOOTHING_VOXELS = 1.0


def label_values(img) -> np.ndarray | None:
    """The sorted distinct values of ``img`` when it looks like a label map (at most
    :data:`MAX_AUTO_LABELS` non-negative integers, 0 among them), else None."""
    import SimpleITK as sitk

    vol = sitk.GetArrayViewFromImage(img)
    sample = vol.ravel()[:: max(1, vol.size // 2_000_000)]  # a CT shows its many values in any sample
    if len(np.unique(sample)) > MAX_AUTO_LABELS:
        return None
    vals = np.unique(vol)
    if len(vals) > MAX_AUTO_LABELS or vals[0] != 0 or not np.all(np.floor(vals) == vals):
        return None
    return vals


def label_map_as_hu(img, volume_kind: str = "auto", label: int | None = None):
    """``(image, info)``: a segmentation label map turned into air (:data:`LABEL_AIR`) in the
    airway's label and tissue elsewhere, with ``info`` {'labels', 'label'}; an intensity
    volume as it is, with ``info`` None. See ``CtConfig.volume_kind``."""
    import SimpleITK as sitk

    if volume_kind not in ("auto", "hu", "label"):
        raise InputError(f"ct.volume_kind {volume_kind!r}: use auto, hu or label")
    if volume_kind == "hu":
        return img, None
    vals = label_values(img)
    if vals is None:
        if volume_kind == "label":
            raise InputError("ct.volume_kind is 'label' but the volume is no label map (more than "
                             f"{MAX_AUTO_LABELS} distinct values, negative or non-integer ones); use --set ct.volume_kind=hu")
        return img, None
    nonzero = [int(v) for v in vals if v != 0]
    if label is None:
        if len(nonzero) != 1:
            raise InputError(f"the volume looks like a label map with labels {', '.join(map(str, nonzero)) or 'none but 0'}; "
                             "pass --set ct.label=K (the airway's label), or --set ct.volume_kind=hu if it is a CT")
        label = nonzero[0]
    elif int(label) not in nonzero:
        raise InputError(f"ct.label {label} is not in the label map (labels {', '.join(map(str, nonzero))})")
    from scipy import ndimage

    vol = sitk.GetArrayViewFromImage(img)
    # a voxel mask's boundary is a staircase of voxel faces, on which the ICP jitters from step to
    # step; smoothed by one voxel its 0.5 level is a smooth surface (moved ~sigma^2 / (2 r) inwards
    # on a lumen of radius r: 0.025 mm at 0.5 mm voxels and r = 5 mm)
    inside = ndimage.gaussian_filter((vol == label).astype(np.float32), sigma=LABEL_SMOOTHING_VOXELS, mode="nearest")
    out = sitk.GetImageFromArray((LABEL_TISSUE + inside * (LABEL_AIR - LABEL_TISSUE)).astype(np.float32))
    out.CopyInformation(img)
    return out, {"labels": nonzero, "label": int(label)}


def extract_airway(img, *, threshold_hu: float, hu_offset: str = "auto", seed_point_mm=None,
                   min_air_voxels: int = 50, smoothing_iterations: int = 10, target_triangles: int = 0,
                   whole_air: bool = False):
    """Airway wall of a CT image as ``(vertices_mm, faces, info, warnings)``.

    ``whole_air``: every air voxel is the airway (a label map, :func:`label_map_as_hu`): no
    component is chosen and nothing is taken for the outside of the body.
    The winding is not oriented yet: clean the mesh, then call :func:`orient_into_air`.
    """
    import SimpleITK as sitk
    from scipy import ndimage
    from skimage.measure import marching_cubes

    vol = sitk.GetArrayFromImage(img).astype(np.float32)  # (z, y, x)
    warnings: list[str] = []
    thr = float(threshold_hu)
    if hu_offset == "auto" and float(vol.min()) >= 0.0 and thr < 0:
        thr += 1024.0
        warnings.append(f"values are all >= 0: taken as HU + 1024, threshold {threshold_hu:g} HU -> {thr:g}")
    air = vol < thr
    if not air.any():
        raise InputError(f"no voxel below the threshold {thr:g}: the CT volume holds no air; check --threshold")
    seed_index = None
    if seed_point_mm is not None:
        try:
            ijk = img.TransformPhysicalPointToIndex([float(c) for c in seed_point_mm])
        except (RuntimeError, TypeError) as exc:
            raise InputError(f"bad seed point {seed_point_mm}: {exc}") from exc
        if not all(0 <= ijk[d] < img.GetSize()[d] for d in range(3)):
            raise InputError(f"seed point {seed_point_mm} mm lies outside the CT volume")
        seed_index = (ijk[2], ijk[1], ijk[0])
    if whole_air:
        mask, how = air, "label map"
    else:
        mask, how = airway_component(air, seed_index, min_air_voxels)
    # the chosen component keeps its intensities; everything else is raised to at least just
    # above the threshold, so that only this component's wall is extracted (sub-voxel where it
    # borders tissue, a cut where it touches other air, e.g. at the nostrils)
    step = max(1e-3 * float(np.ptp(vol)), 1e-3)
    field = np.where(mask, vol, np.maximum(vol, thr + step)).astype(np.float32)
    field = np.pad(field, 1, mode="constant", constant_values=thr + step)
    try:
        verts_zyx, faces, _, _ = marching_cubes(field, level=thr, spacing=(1.0, 1.0, 1.0), allow_degenerate=False)
    except (ValueError, RuntimeError) as exc:
        raise InputError(f"no iso-surface at {thr:g} around the airway component ({exc})") from exc
    # drop the artificial cuts (where the component touches other air or the volume's border):
    # there the real image is air on both sides, on the wall it crosses the threshold
    real = ndimage.map_coordinates(vol, (verts_zyx - 1.0).T, order=1, mode="nearest")
    air_level = float(np.median(vol[mask]))
    cut = real < thr - 0.5 * (thr - air_level)
    keep = ~cut[faces].any(axis=1)
    n_cut = int((~keep).sum())
    if keep.sum() < 4:
        raise InputError(f"the airway component has no wall crossing {thr:g} (only cuts); check --threshold")
    faces = faces[keep]
    used = np.unique(faces)
    remap = np.full(len(verts_zyx), -1, np.int64)
    remap[used] = np.arange(len(used))
    verts_zyx, faces = verts_zyx[used], remap[faces]
    # continuous index (x, y, z) -> physical point
    idx_xyz = verts_zyx[:, ::-1].astype(np.float64) - 1.0  # undo the padding
    D = np.array(img.GetDirection()).reshape(3, 3)
    sp = np.array(img.GetSpacing())
    org = np.array(img.GetOrigin())
    V = org + (idx_xyz * sp) @ D.T
    F = np.asarray(faces, dtype=np.int64)
    if smoothing_iterations > 0:
        import trimesh

        m = trimesh.Trimesh(V, F, process=False)
        trimesh.smoothing.filter_taubin(m, iterations=int(smoothing_iterations))
        V = np.asarray(m.vertices)
    if target_triangles and len(F) > target_triangles:
        V, F, _ = decimate(V, F, target_triangles)
    info = {"threshold": thr, "component": how, "air_voxels": int(mask.sum()), "cut_faces_dropped": n_cut, "spacing_mm": sp.tolist(), "size": list(img.GetSize())}
    return V, F, info, warnings


def orient_into_air(img, V: np.ndarray, F: np.ndarray, threshold: float, labels: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Flip components whose face normals point into tissue (sampled half a voxel off the wall)."""
    import SimpleITK as sitk
    from scipy import ndimage

    vol = sitk.GetArrayFromImage(img)
    D = np.array(img.GetDirection()).reshape(3, 3)
    sp = np.array(img.GetSpacing())
    org = np.array(img.GetOrigin())
    labels = np.zeros(len(F), np.int64) if labels is None else labels
    tri = V[F]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    rng = np.random.default_rng(0)
    F = F.copy()
    flipped = 0
    for c in np.unique(labels):
        ids = np.flatnonzero(labels == c)
        pick = ids if len(ids) <= 500 else rng.choice(ids, 500, replace=False)
        probe = tri[pick].mean(axis=1) + fn[pick] * 0.75 * sp.min()
        cont = (np.linalg.solve(D, (probe - org).T).T / sp)[:, ::-1]  # (z, y, x) continuous index
        vals = ndimage.map_coordinates(vol, cont.T, order=1, mode="nearest")
        if np.mean(vals < threshold) < 0.5:
            F[ids] = F[ids][:, ::-1]
            flipped += 1
    return F, flipped
