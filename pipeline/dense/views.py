"""Views of an SfM model at the working resolution of the plane sweep (COLMAP pixel convention).

COLMAP's continuous image coordinates put the centre of pixel ``(i, j)`` at ``(i + 0.5, j + 0.5)``;
the dense stage keeps that convention throughout, so ``grid_sample(align_corners=False)`` takes
``2 u / W - 1`` directly.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from pipeline.dense.colmap_io import is_model_dir
from pipeline.errors import InputError


VIEW_CACHE = 24
"""Views whose images are held in memory at once (least recently used dropped): the dense stage
streams images, sweep tensors and depth maps through this many slots, so its peak memory does not
grow with the number of keyframes. Sources and consistency neighbours of sequential keyframes are
near each other, so a reference and all its neighbours fit."""


class View:
    """One registered keyframe at working resolution.

    Images are given directly (``gray``, ``color``, ``mask``) or read on first use by ``loader``
    (name -> (gray, color, mask)), which caches only the most recently used views.
    """

    def __init__(self, name: str, K: np.ndarray, cam_from_world: np.ndarray, gray: np.ndarray | None = None,
                 color: np.ndarray | None = None, mask: np.ndarray | None = None,
                 point_ids: np.ndarray | None = None, *, shape: tuple[int, int] | None = None,
                 loader: Callable[[str], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None):
        self.name = name
        self.K = K
        """3x3 intrinsics at working resolution (COLMAP convention)."""
        self.cam_from_world = cam_from_world
        """4x4 rigid transform, SfM units."""
        self.point_ids = np.zeros(0, np.int64) if point_ids is None else point_ids
        """ids of the sparse points this view observes."""
        if gray is None and loader is None:
            raise ValueError("View needs its images or a loader")
        self._images = None if gray is None else (gray, color, mask)
        self._loader = loader
        self._shape = tuple(gray.shape) if gray is not None else shape

    def images(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(gray (H, W) float32 0..255, color (H, W, 3) uint8 RGB, mask (H, W) bool)."""
        return self._images if self._images is not None else self._loader(self.name)

    @property
    def gray(self) -> np.ndarray:
        return self.images()[0]

    @property
    def color(self) -> np.ndarray:
        return self.images()[1]

    @property
    def mask(self) -> np.ndarray:
        return self.images()[2]

    @property
    def center(self) -> np.ndarray:
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t

    @property
    def shape(self) -> tuple[int, int]:
        return self._shape


@dataclass
class SparseModel:
    views: list[View]
    points: np.ndarray
    """(P, 3) sparse points, SfM units."""
    point_index: dict[int, int]
    """COLMAP point3D id -> row of ``points``."""
    colmap_size: tuple[int, int]
    """(width, height) of the model's camera."""


#: COLMAP's pinhole models with polynomial lens distortion: with every distortion coefficient 0
#: they are pinhole cameras (COLMAP's own undistorter then copies the images and keeps the model;
#: SIMPLE_RADIAL is the default camera of a user's ``colmap`` SfM)
_PERSPECTIVE_DISTORTED = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def is_pinhole_camera(cam) -> bool:
    """Whether a ``pycolmap.Camera`` projects like a pinhole: PINHOLE, SIMPLE_PINHOLE, or a
    perspective model with every distortion coefficient 0 (fisheye models never)."""
    if cam.model_name in ("PINHOLE", "SIMPLE_PINHOLE"):
        return True
    if cam.model_name not in _PERSPECTIVE_DISTORTED:
        return False
    extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
    return all(x == 0.0 for x in extra)


def load_model(model_dir: Path, frames_dir: Path | None, max_size_px: int, *, images_dir: Path | None = None,
               masks_dir: Path | None = None) -> SparseModel:
    """Read the COLMAP model and the keyframes/masks, resized to ``max_size_px`` (longer side).

    Images are read from ``images_dir`` (default ``frames_dir/images``) by the model's image
    names, masks from ``masks_dir`` (default ``frames_dir/masks``; all valid where absent).
    """
    import pycolmap

    model_dir = Path(model_dir)
    images_dir = Path(images_dir) if images_dir is not None else Path(frames_dir) / "images"
    masks_dir = Path(masks_dir) if masks_dir is not None else (Path(frames_dir) / "masks" if frames_dir else None)
    if not is_model_dir(model_dir):
        raise InputError(f"{model_dir} holds no COLMAP model (cameras, images, points3D .bin or .txt); run the sfm "
                         "stage first")
    rec = pycolmap.Reconstruction(str(model_dir))
    ids = list(rec.points3D.keys())
    points = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    point_index = {pid: k for k, pid in enumerate(ids)}
    views = []
    size = None
    sources: dict[str, tuple] = {}

    @functools.lru_cache(maxsize=VIEW_CACHE)
    def load(name: str):
        return _read_view_images(*sources[name])

    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        img = rec.image(image_id)
        cam = rec.cameras[img.camera_id]
        if not is_pinhole_camera(cam):
            raise InputError(f"{model_dir}: camera model {cam.model_name} with lens distortion; the dense stage needs "
                             "undistorted images (PINHOLE; run colmap image_undistorter, or pass the sparse workspace "
                             "with its images/ to undistort them)")
        size = (cam.width, cam.height)
        s = min(1.0, max_size_px / max(cam.width, cam.height)) if max_size_px > 0 else 1.0
        w, h = max(8, int(round(cam.width * s))), max(8, int(round(cam.height * s)))
        sx, sy = w / cam.width, h / cam.height
        K = np.asarray(cam.calibration_matrix(), np.float64).copy()
        K[0] *= sx
        K[1] *= sy
        T = np.eye(4)
        T[:3, :4] = np.asarray(img.cam_from_world().matrix())
        path = images_dir / img.name
        if not path.is_file():
            raise InputError(f"cannot read image {path} of the model {model_dir}; rerun the frames stage (or put "
                             "the workspace's images there)")
        mpath = masks_dir / img.name if masks_dir is not None else None
        sources[Path(img.name).stem] = (path, mpath if mpath is not None and mpath.is_file() else None,
                                        (cam.width, cam.height), (w, h))
        pids = np.array([p.point3D_id for p in img.points2D if p.has_point3D()], np.int64)
        views.append(View(name=Path(img.name).stem, K=K, cam_from_world=T, point_ids=pids, shape=(h, w), loader=load))
    if len(views) < 2:
        raise InputError(f"{model_dir}: {len(views)} registered view(s); dense stereo needs at least 2")
    return SparseModel(views=views, points=points, point_index=point_index, colmap_size=size)


def _read_view_images(path: Path, mask_path: Path | None, colmap_size: tuple[int, int], size: tuple[int, int]):
    """(gray float32, RGB uint8, mask bool) of one keyframe at working size ``size`` (w, h)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"cannot read keyframe {path}; rerun the frames stage")
    if (bgr.shape[1], bgr.shape[0]) != colmap_size:
        raise InputError(f"{path} is {bgr.shape[1]}x{bgr.shape[0]}, the SfM camera {colmap_size[0]}x{colmap_size[1]}")
    m = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 127 if mask_path is not None else np.ones(bgr.shape[:2], bool)
    if size != colmap_size:
        bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
        m = cv2.resize(m.astype(np.uint8) * 255, size, interpolation=cv2.INTER_AREA) >= 250
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return gray, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), m


#: views whose shared points and triangulation angles are compared per view: the views sharing
#: the most points (every other view of a model of up to this many + 1). On a long video the
#: pairwise comparison of every view with every other grew as the square of the views (600
#: keyframes: over half an hour before the first depth map); this keeps it linear.
MAX_SOURCE_CANDIDATES = 64


def _shared_point_counts(views) -> np.ndarray:
    """(V, V) number of sparse points each pair of views shares (one sparse product)."""
    from scipy.sparse import csr_matrix

    rows = np.concatenate([np.full(len(v.point_ids), i) for i, v in enumerate(views)]) if views else np.zeros(0, int)
    ids = np.concatenate([np.asarray(v.point_ids, np.int64) for v in views]) if views else np.zeros(0, np.int64)
    _, col = np.unique(ids, return_inverse=True)
    A = csr_matrix((np.ones(len(ids), np.int32), (rows, col)), shape=(len(views), int(col.max()) + 1 if len(col) else 0))
    A.sum_duplicates()
    A.data[:] = 1  # a point listed twice in one view counts once, as in a set
    return np.asarray((A @ A.T).todense())


def _candidate_sources(shared_row: np.ndarray, r: int, max_candidates: int | None) -> list[int]:
    """Views sharing >= 3 points with view ``r``, at most ``max_candidates`` of those sharing the
    most (ties: the lower view index), in view order."""
    ok = np.flatnonzero(shared_row >= 3)
    ok = ok[ok != r]
    if max_candidates is not None and len(ok) > max_candidates:
        keep = np.lexsort((ok, -shared_row[ok]))[:max_candidates]
        ok = np.sort(ok[keep])
    return ok.tolist()


def select_sources(model: SparseModel, num_sources: int, min_angle_deg: float, num_wide: int = 0, *,
                   max_candidates: int | None = MAX_SOURCE_CANDIDATES) -> list[list[int]]:
    """Source views per view: most shared sparse points, weighted towards a useful baseline.

    Score of a pair = shared points x min(1, (median triangulation angle / 5 deg)^2); pairs with a
    median angle below ``min_angle_deg`` are skipped. ``num_wide`` of the ``num_sources`` are
    instead the views of widest median angle among those sharing at least a quarter of the best
    pair's points: far surface (down a tube) needs the long baselines, near surface the short
    ones, and the per-pixel best-k aggregation takes whichever sees a pixel best. Views sharing no
    points fall back to the nearest camera centres. Each view is compared with the
    ``max_candidates`` views that share the most points with it (None: with every view, the
    quadratic oracle; the same sources on a model of up to ``max_candidates`` + 1 views).
    """
    views = model.views
    ids = [np.unique(np.asarray(v.point_ids, np.int64)) for v in views]
    known = np.array(sorted(model.point_index), np.int64)
    known_rows = np.array([model.point_index[int(i)] for i in known], np.int64)
    centers = np.array([v.center for v in views])
    shared_counts = _shared_point_counts(views)
    out = []
    for r in range(len(views)):
        cands = []
        for s in _candidate_sources(shared_counts[r], r, max_candidates):
            shared = np.intersect1d(ids[r], ids[s], assume_unique=True)
            at = np.minimum(np.searchsorted(known, shared), max(len(known) - 1, 0))
            P = model.points[known_rows[at[known[at] == shared]]] if len(known) else model.points[:0]
            a = P - centers[r]
            b = P - centers[s]
            cosang = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)
            ang = float(np.degrees(np.median(np.arccos(np.clip(cosang, -1, 1)))))
            if ang < min_angle_deg:
                continue
            cands.append((len(shared) * min(1.0, (ang / 5.0) ** 2), s, len(shared), ang))
        cands.sort(reverse=True)
        n_wide = min(num_wide, max(0, num_sources - 1))
        chosen = [c[1] for c in cands[: num_sources - n_wide]]
        if n_wide and cands:
            most = max(c[2] for c in cands)
            wide = sorted((c for c in cands if c[1] not in chosen and c[2] >= 0.25 * most), key=lambda c: -c[3])
            chosen += [c[1] for c in wide[:n_wide]]
            chosen += [c[1] for c in cands if c[1] not in chosen][: num_sources - len(chosen)]
        if len(chosen) < min(num_sources, len(views) - 1):
            dist = np.linalg.norm(centers - centers[r], axis=1)
            for s in np.argsort(dist):
                if len(chosen) >= num_sources:
                    break
                if s != r and s not in chosen:
                    chosen.append(int(s))
        out.append(chosen)
    return out


def depth_range(model: SparseModel, r: int, margin: float) -> tuple[float, float] | None:
    """(min, max) depth of view ``r`` from its sparse points, widened by ``margin``; None if too few."""
    v = model.views[r]
    rows = [model.point_index[p] for p in v.point_ids.tolist() if p in model.point_index]
    if len(rows) < 5:
        return None
    X = model.points[rows]
    z = (X @ v.cam_from_world[:3, :3].T + v.cam_from_world[:3, 3])[:, 2]
    z = z[z > 0]
    if len(z) < 5:
        return None
    lo, hi = np.percentile(z, [1, 99])
    inv_hi, inv_lo = 1.0 / lo, 1.0 / hi
    span = inv_hi - inv_lo
    inv_hi += margin * span + 0.0
    inv_lo = max(inv_lo - margin * span, inv_lo * 0.25)
    return 1.0 / inv_hi, 1.0 / inv_lo
