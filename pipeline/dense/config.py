"""Configuration of the ``dense`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DenseConfig:
    """Multi-view stereo, fusion, clean-up and surface reconstruction."""

    backend: str = "auto"
    """'auto' (COLMAP PatchMatch where pycolmap has CUDA, else torch plane sweep), 'colmap' or 'torch'."""

    preset: str = "quality"
    """'quality' uses the values below as they are; 'fast' replaces those left at their
    defaults by half the resolution, half the hypotheses and a 3x3 NCC window (~6x faster)."""

    max_image_size_px: int = 400
    """Longer side of the images the plane sweep works on (pixels; smaller frames are not
    enlarged). The cloud's voxel is one working pixel, so its point count grows with the square of
    this and the time about as fast: on sinus-seq35 320 / 400 / 480 px give 65k / 112k / 173k points."""

    num_hypotheses: int = 64
    """Inverse-depth planes of the coarse sweep (at ``coarse_scale`` resolution)."""

    coarse_scale: float = 0.5
    """Resolution of the coarse plane sweep relative to the working size (1 = single level)."""

    num_refine_hypotheses: int = 8
    """Per-pixel inverse-depth hypotheses of the refinement sweep (0 = no refinement)."""

    refine_range_steps: float = 2.0
    """Half-width of the refinement sweep in coarse inverse-depth steps."""

    refine_passes: int = 2
    """Refinement sweeps: after the first, a pixel whose best hypothesis lies on the edge of its
    range (the coarse answer was more than ``refine_range_steps`` off) is swept again around it,
    up to this many sweeps in all; a pixel still on the edge is rejected as before."""

    num_sources: int = 4
    """Source views per reference view (chosen by co-visibility and baseline)."""

    num_wide_sources: int = 2
    """Of the source views, this many are the widest-baseline views that still share a quarter
    of the best pair's sparse points (far surface down the tube needs long baselines)."""

    num_consistency_views: int = 10
    """Neighbouring depth maps checked for geometric consistency (chosen like the sources)."""

    num_best_sources: int = 2
    """Costs averaged per pixel over this many best source views (occlusion robustness)."""

    ncc_window_px: int = 7
    """Side of the NCC window (odd, pixels of the working resolution)."""

    min_tri_angle_deg: float = 1.0
    """Source views seeing the shared sparse points under a smaller angle are not chosen."""

    ncc_highpass_px: float = 8.0
    """Match on images minus their local mean at this Gaussian scale (working pixels; 0 = the
    images as they are): the shading of the tip light stays put while the tissue moves, and on
    weak texture it makes a far, parallax-free depth correlate best (see
    :func:`pipeline.dense.mvs.highpass`). ``min_texture`` then measures the texture alone.
    Measured with ``ncc_window_px`` 7 against 0 / 5 (``benchmarks/dense.md``): on the realistic
    real-airway phantom the accepted depths off by more than 20 % fall from 25 % to 7-13 % and
    the cloud's p90 from 21 mm to about 2 mm; sinus-seq35 keeps 55.7 % of each view (54.8 %) and
    119k points (112k); the 20-frame test phantom median 0.041 mm (0.039), completeness 52 % (52 %)."""

    depth_margin: float = 0.3
    """Widen the sparse-point inverse-depth range of each view by this fraction on each side."""

    depth_median_px: int = 5
    """Median filter of each depth map before the consistency check (0 = off, 3 or 5 pixels):
    takes the matching noise of low-texture tissue out of the depths (an isolated depth whose
    window is mostly empty becomes empty); the check's tolerances stay as they are."""

    geometric_passes: int = 2
    """Passes after the sweep in which each view also tries, per pixel, the depths its
    consistency neighbours found there (their maps projected into it) and keeps the one of best
    NCC + ``geometric_weight`` x agreeing neighbours (0 = off); ``min_ncc``, ``min_texture`` and
    the consistency check apply as before (see :mod:`pipeline.dense.geometric`)."""

    geometric_weight: float = 0.1
    """NCC bonus per neighbour that agrees with a hypothesis (within ``max_rel_depth_diff``)."""

    geometric_max_support: int = 2
    """Agreeing neighbours counted at most in the bonus."""

    min_ncc: float = 0.5
    """Drop depths whose aggregated NCC is below this (0..1)."""

    min_texture: float = 1.5
    """Drop pixels whose grey standard deviation in the NCC window is below this (0..255)."""

    min_consistent_views: int = 2
    """Keep a depth only when at least this many neighbouring depth maps agree with it."""

    max_reproj_error_px: float = 1.0
    """Geometric consistency: largest forward-backward reprojection error (working pixels)."""

    max_rel_depth_diff: float = 0.025
    """Geometric consistency: largest relative depth difference."""

    min_fused_angle_deg: float = 2.5
    """Geometric consistency: drop a pixel's point when the widest angle between its ray and the
    rays of the views that confirm it is below this (degrees; 0 = off): a point triangulated by
    too short a baseline has a depth error the relative tolerance above does not bound."""

    voxel_size: float = 0.0
    """Voxel of the fused cloud in SfM units (0 = automatic: one working pixel at the median
    depth)."""

    outlier_neighbors: int = 12
    """Statistical outlier removal: neighbours per point (0 = off)."""

    outlier_std_ratio: float = 2.0
    """Statistical outlier removal: a point whose mean distance to its neighbours exceeds this
    multiple of the neighbours' own (median) mean distance is removed (relative to the local
    density, so the sparser far wall of a tube is kept)."""

    poisson_depth: int = 8
    """Octree depth of the screened Poisson surface (0 = no surface)."""

    poisson_trim_quantile: float = 0.1
    """Remove the Poisson vertices of lowest density, this fraction of them (0..1)."""

    num_threads: int = 2
    """torch / Open3D threads."""

    device: str = "auto"
    """torch device for the plane sweep: 'auto' (CUDA when available), 'cpu' or 'cuda'."""

    fragments: bool = True
    """Also reconstruct every further SfM fragment (``sfm/fragments/<k>``, k >= 1, see
    ``sfm.min_fragment_frames``) into ``dense/fragments/<k>/``, one after the other (the memory
    held does not grow with their number); False: the largest model only."""
