"""Configuration of the ``report`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ReportConfig:
    """Error maps, statistics, plots and the HTML report."""

    max_distance_mm: float = 5.0
    """Distances are capped at this value (mm) in coverage maps and colour scales."""

    inlier_threshold_mm: float = 2.0
    """A cloud point with |signed distance| at most this (mm) counts as an inlier."""

    coverage_threshold_mm: float = 2.0
    """A CT vertex with a reconstruction point within this distance (mm) counts as covered."""

    signed_color_range_mm: float = 0.0
    """Signed distances are coloured over [-r, r] (mm); 0 = auto: p95 of |d| up to 0.5 mm, <= max_distance_mm."""

    histogram_bin_mm: float = 0.1
    """Width (mm) of the signed-distance histogram bins over [-max_distance_mm, max_distance_mm]."""

    html_max_faces: int = 100_000
    """The CT mesh and the surface are decimated to at most this many triangles in report.html."""

    html_max_points: int = 50_000
    """The cloud is subsampled (uniformly at random, seed 0) to at most this many points in report.html (<= 0: all points)."""

    png_views: int = 3
    """Number of viewpoints rendered off-screen for the PNG distance colour maps."""

    png_size_px: int = 900
    """Width and height (pixels) of each PNG rendering."""

    png_max_faces: int = 20_000
    """The meshes are decimated to at most this many triangles for the PNG renderings."""

    png_max_points: int = 30_000
    """The cloud is subsampled to at most this many points for the PNG renderings (<= 0: all points)."""
