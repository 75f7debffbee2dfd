"""Configuration of the ``ct`` stage."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass
class CtConfig:
    """CT target: a mesh file or a volume turned into the airway surface."""

    units: str = "mm"
    """Units of a mesh input: 'mm', 'cm' or 'm' (volumes carry their own spacing in mm)."""

    threshold_hu: float = -400.0
    """Iso-value (Hounsfield units) of the airway wall in a CT volume: air is below it."""

    hu_offset: str = "auto"
    """'auto': a volume whose values are all >= 0 is taken as stored HU + 1024 (common for
    unsigned scanners) and the threshold is shifted, with a warning; 'none': use values as HU."""

    volume_kind: str = "auto"
    """What a CT volume's values are: 'hu' (intensities, the wall is the ``threshold_hu``
    iso-surface), 'label' (a segmentation label map, e.g. exported from 3D Slicer: the airway is
    the voxels of ``label``) or 'auto' (a label map when the volume holds at most 16 distinct
    non-negative integers, 0 among them; else HU)."""

    label: Optional[int] = None
    """The airway's label in a label map; None = the one non-zero label (a map with several
    labels needs it)."""

    seed_point_mm: Optional[list[float]] = None
    """Physical point (x, y, z in mm, the image's frame) inside the airway; None = choose the
    largest air region that is not the outside of the body."""

    min_air_voxels: int = 50
    """Smallest air component (voxels) accepted as the airway."""

    smoothing_iterations: int = 10
    """Taubin smoothing iterations of the extracted surface (0 = none; volume input only)."""

    target_triangles: int = 0
    """Decimate the extracted or loaded surface to about this many triangles (0 = keep)."""

    max_nonmanifold_fraction: float = 0.05
    """Refuse a mesh whose fraction of non-manifold edges (shared by > 2 faces) exceeds this."""

    orient_rays: int = 400
    """Rays cast per connected component to decide which side is the lumen."""
