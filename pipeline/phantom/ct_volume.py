"""Synthetic CT volume (HU) whose -400 HU iso-surface is the airway wall.

Voxel ``(i, j, k)`` (x, y, z indices) has its centre at ``origin_mm + voxel_mm * (i, j, k)`` in the
mesh/CT frame (identity direction). ``ct.nii.gz`` is written with SimpleITK, so SimpleITK reads back
exactly this origin/spacing/direction (ITK physical space = the mesh frame); nibabel reports the
same data in RAS, i.e. with the x and y axes negated.

The value is a function of the signed distance ``sd`` to the wall (positive in the lumen):
air in the lumen (closed by flat caps across the open ends of the mesh) and outside the body,
soft tissue in a shell of ``body_thickness_mm`` around the
airway, a posterior bone plate inside the tissue, with a linear partial-volume ramp of
``(tissue - (-400)) / transition_mm`` HU/mm through the wall, so that linear interpolation
(marching cubes) at -400 HU lands on the wall; then Gaussian noise.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import map_coordinates

from pipeline.io_utils import atomic_path
from pipeline.log import get_logger
from pipeline.phantom.anatomy import Airway, _Closest, cap_open_ends
from pipeline.phantom.config import CtVolumeConfig

log = get_logger(__name__)

ISO_HU = -400.0


@dataclass
class CtVolume:
    """HU volume, array axes (z, y, x) as SimpleITK stores them."""

    hu: np.ndarray
    """(Z,Y,X) int16 Hounsfield units."""
    origin_mm: np.ndarray
    """(3,) x, y, z of the centre of voxel (0,0,0), mm."""
    voxel_mm: float
    """Isotropic spacing, mm."""

    def save(self, path: str | Path) -> Path:
        import SimpleITK as sitk

        img = sitk.GetImageFromArray(self.hu)
        img.SetSpacing((self.voxel_mm,) * 3)
        img.SetOrigin(tuple(float(v) for v in self.origin_mm))
        img.SetDirection((1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0))
        path = Path(path)
        with atomic_path(path) as tmp, tempfile.TemporaryDirectory(dir=path.parent, prefix=".ct.") as d:
            # SimpleITK picks the NIfTI writer from the full '.nii.gz' name: write there, then move
            sitk.WriteImage(img, str(Path(d) / "ct.nii.gz"), useCompression=True)
            os.replace(Path(d) / "ct.nii.gz", tmp)
        return path


class _LumenSdf:
    """Signed distance to a closed mesh, positive inside (the lumen); sign by ray parity (3 rays)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from pipeline._o3d import o3d

        self.offset = vertices.mean(0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor((vertices - self.offset).astype(np.float32)),
                                 o3d.core.Tensor(faces.astype(np.uint32)))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        from pipeline._o3d import o3d

        q = o3d.core.Tensor((points - self.offset).astype(np.float32))
        return -self.scene.compute_signed_distance(q, nsamples=3).numpy().astype(np.float64)


def _remove_islands(sd: np.ndarray, max_voxels: int) -> None:
    """Flip the sign of small isolated lumen or tissue regions (ray-parity errors), in place."""
    from scipy import ndimage

    for mask in (sd > 0, sd <= 0):
        lab, n = ndimage.label(mask)
        if n <= 1:
            continue
        size = np.bincount(lab.ravel())
        size[0] = 0
        small = (size < max_voxels) & (size < size.max())
        small[0] = False
        if small.any():
            flip = small[lab]
            sd[flip] = -sd[flip]
            log.debug("CT: flipped %d voxels in %d small islands", int(flip.sum()), int(small.sum()))


def hu_from_signed_distance(sd_mm: np.ndarray, cfg: CtVolumeConfig) -> np.ndarray:
    """HU of the lumen/wall/tissue/outside-air profile as a function of the signed distance (lumen > 0)."""
    slope = (cfg.tissue_hu - ISO_HU) / cfg.transition_mm
    wall = np.clip(ISO_HU - slope * sd_mm, cfg.air_hu, cfg.tissue_hu)
    u = -sd_mm - cfg.body_thickness_mm  # > 0 outside the body surface
    skin = np.clip(ISO_HU - slope * u, cfg.air_hu, cfg.tissue_hu)
    return np.minimum(wall, skin)


def make_ct(airway: Airway, cfg: CtVolumeConfig, seed: int) -> CtVolume:
    """Voxelise the airway into a CT volume (see the module docstring)."""
    h = float(cfg.voxel_mm)
    margin = cfg.body_thickness_mm + cfg.air_margin_mm
    lo = np.floor((airway.vertices_mm.min(0) - margin) / h) * h
    hi = airway.vertices_mm.max(0) + margin
    shape = np.ceil((hi - lo) / h).astype(int) + 1  # x, y, z
    # the lumen is closed at the open ends of the mesh by flat caps (not part of ct_mesh.ply), so
    # that the airway is an air region enclosed by the body, as in a real CT
    cv, cf, _ = cap_open_ends(airway.vertices_mm, airway.faces)
    closest = _Closest(cv, cf)
    sdf = _LumenSdf(cv, cf)
    # coarse exact signed distance, then exact values in a narrow band around the wall and the skin
    hc = 4 * h
    cshape = np.ceil((shape - 1) * h / hc).astype(int) + 2
    cax = [lo[k] + hc * np.arange(cshape[k]) for k in range(3)]
    cg = np.stack(np.meshgrid(*cax, indexing="ij"), -1).reshape(-1, 3)
    _, fid, _ = closest.query(cg)
    sd_c = sdf(cg)
    outward = -closest.face_normals[fid]
    posterior_c = outward[:, 1]  # bone plate on the +y side of the airway
    sd_c = sd_c.reshape(cshape)
    posterior_c = posterior_c.reshape(cshape)
    log.debug("CT grid %s voxels (coarse %s)", tuple(shape), tuple(cshape))
    sd = np.empty(tuple(shape[::-1]), np.float32)  # (z, y, x)
    post = np.empty_like(sd)
    # trilinear interpolation of a 1-Lipschitz function errs by at most sqrt(3) * hc: exact values
    # are needed only where the wall ramp is not saturated (|sd| < ramp widths)
    ramp = max(cfg.transition_mm, cfg.transition_mm * (ISO_HU - cfg.air_hu) / (cfg.tissue_hu - ISO_HU))
    band = np.sqrt(3) * hc + ramp + h
    ratio = h / hc
    for kz in range(shape[2]):  # slab by slab keeps memory small
        iy, ix = np.mgrid[0:shape[1], 0:shape[0]]
        coords = np.stack([ix * ratio, iy * ratio, np.full(ix.shape, kz * ratio)], 0).reshape(3, -1)
        s = map_coordinates(sd_c, coords, order=1, mode="nearest")
        post[kz] = map_coordinates(posterior_c, coords, order=1, mode="nearest").reshape(ix.shape)
        near = np.abs(s) < band
        if near.any():
            pts = np.stack([lo[0] + h * ix.ravel()[near], lo[1] + h * iy.ravel()[near],
                            np.full(int(near.sum()), lo[2] + h * kz)], 1)
            s[near] = sdf(pts)
        sd[kz] = s.reshape(ix.shape)
    _remove_islands(sd, max_voxels=int(125.0 / h**3))
    hu = hu_from_signed_distance(sd, cfg)
    # bone: a posterior plate inside the tissue, away from air on both sides
    u = -sd
    lo_b, hi_b = cfg.bone_depth_mm, cfg.bone_depth_mm + cfg.bone_thickness_mm
    if hi_b < cfg.body_thickness_mm - 1.0:
        ramp = np.clip(np.minimum(u - lo_b, hi_b - u) / 0.5, 0, 1) * np.clip((post - 0.3) / 0.2, 0, 1)
        hu = hu + ramp * (cfg.bone_hu - cfg.tissue_hu)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2024]))
    hu = hu + rng.normal(0.0, cfg.noise_hu, hu.shape).astype(np.float32)
    hu = np.clip(np.round(hu), -1024, 3071).astype(np.int16)
    return CtVolume(hu, lo.astype(np.float64), h)
