"""Configuration of the ``sfm`` stage."""

from __future__ import annotations

from dataclasses import dataclass

MATCHERS = ("auto", "sift", "flow", "sift+flow")


@dataclass
class SfmConfig:
    """Masked SIFT and optical-flow tracks, pycolmap verification and incremental mapping."""

    matcher: str = "auto"
    """Correspondences: ``sift`` (pycolmap SIFT), ``flow`` (grid corners tracked by DIS optical
    flow, keypoints shared across frames), ``sift+flow`` (both, verified together) or ``auto``
    (``sift+flow`` where SIFT is sparse, see ``auto_flow_below_sift_per_kpx``, else ``sift``)."""

    auto_flow_below_sift_per_kpx: float = 10.0
    """``auto``: add flow tracks when the keyframes have fewer SIFT features than this per 1000
    valid pixels (median over keyframes; measured: real sinus frames 2.8, the demo phantom 25)."""

    min_registered_fraction: float = 0.5
    """Fail the stage when fewer than this fraction of keyframes is registered (0..1)."""

    max_num_features: int = 8192
    """Most SIFT features per image."""

    sift_peak_threshold: float = 0.004
    """SIFT detection threshold (COLMAP default 0.0067); lower finds more features on the
    weak texture of mucosa."""

    sift_domain_size_pooling: bool = False
    """SIFT descriptors pooled over several domain sizes (COLMAP's DSP-SIFT)."""

    sift_affine_shape: bool = False
    """Estimate the affine shape of SIFT keypoints (COLMAP's covariant detector)."""

    exhaustive_max_frames: int = 150
    """Match SIFT over every pair of keyframes up to this many keyframes (a scope that returns
    to a place overlaps with frames far apart in time); above it, a sequential window."""

    sequential_overlap: int = 10
    """Match each keyframe with this many following keyframes (above ``exhaustive_max_frames``)."""

    flow_grid_px: int = 8
    """Cell size of the optical-flow keypoint grid (px of the keyframes); one keypoint per cell."""

    flow_window: int = 4
    """Match flow tracks between keyframes up to this many steps apart."""

    flow_fb_max_px: float = 1.0
    """Largest forward-backward flow error of a tracked point (px); larger ones end the track.
    Tighter limits give more exact flow observations but fewer, and are not the default: with the
    final BA, sinus-seq381-part1 at 0.7 / 0.5 px: centre rms 1.10 / 1.06 % of the path (1.0:
    1.17 %), 0.4 and 0.3 px split it (59 of 64 in the largest model); the realistic phantom
    (40 frames, seeds 0 / 1) at 0.5 px 0.51 / 1.11 mm, at 0.7 px 0.36 / 0.76 mm, at 1.0 px
    0.45 / 0.46 mm."""

    flow_overlap_fb_px: float = 1.0
    """Forward-backward error (px) under which a flow point counts as consistent for the checks
    of whether two keyframes overlap (``flow_min_agreeing``, ``flow_min_survival``, tuned at
    1.0), so that a tighter ``flow_fb_max_px`` drops inexact observations without ending every
    track of a pair (sinus-seq381-part1 at ``flow_fb_max_px`` 0.4: fewer than 10 % of the points
    of 2603 -> 2606 within 0.4 px, which cut the pair when the checks counted those)."""

    flow_max_track_frames: int = 0
    """End a flow track after this many keyframes and seed a new one (0 = no limit): each flow
    step adds its error, so a long track drifts off its 3-D point (flow observations of tracks of
    20+ frames reproject at 0.65 px, of 3-4 frames at 0.44 px on sinus-seq381-part1). Not on by
    default: measured with the final BA, 4 / 6 / 10 frames give sinus-seq381-part1 1.00 / 0.99 /
    1.03 % of the path (no limit 1.17 %) but sinus-seq35 0.75 / 0.80 / 0.88 % (0.76 %), and the
    realistic phantom (40 frames, seeds 0 / 1 / 2) 0.42 / 0.65 / 1.51 mm at 4 and
    0.39 / 0.65 / 1.97 mm at 6 (no limit 0.45 / 0.46 / 1.79 mm)."""

    flow_min_eig: float = 1e-4
    """Smallest minimum eigenvalue of the 5x5 structure tensor of a seeded flow keypoint (OpenCV
    ``cornerMinEigenVal`` units); flat pixels are not seeded."""

    flow_min_ncc: float = 0.5
    """Smallest normalised cross-correlation (-1..1) of the 11x11 patches at both ends of a
    flow step of one point."""

    flow_min_agreeing: float = 0.72
    """End every track between two keyframes where fewer than this fraction of the consistent
    flow points has patches that correlate by ``flow_min_ncc``: flow between two places that
    look alike (a cut to another passage) is smooth, passes the forward-backward check and even
    geometric verification, but fewer of its patches agree (65 % across a phantom cut, >= 80 %
    between neighbouring real sinus keyframes)."""

    flow_min_survival: float = 0.1
    """End every track between two keyframes where fewer than this fraction of the tracked points
    survives (the frames do not overlap)."""

    flow_preset: str = "ultrafast"
    """DIS optical-flow preset (``ultrafast``, ``fast``, ``medium``)."""

    flow_finest_scale: int = 0
    """Finest pyramid level of DIS (0 = full resolution, 1 = half; -1 = the preset's)."""

    flow_refine_lk_px: int = 15
    """Refine each tracked point in a window of this many pixels, started from the DIS flow, both
    ways (0 = DIS only); the model is ``flow_refine_gain``'s."""

    flow_refine_gain: bool = True
    """The refinement of ``flow_refine_lk_px`` also fits a gain and offset of each window
    (:func:`pipeline.sfm.flow.gain_lk`) on frames smoothed by ``flow_refine_blur_px``; off:
    OpenCV's pyramidal Lucas-Kanade. The tip light moves with the scope and brightens the wall
    it nears: plain Lucas-Kanade, and DIS alone, read that as motion and shorten the flow of
    forward motion on faint texture. Measured on 11 realistic phantoms (4 anatomies, 1-3 seeds;
    ``benchmarks/sfm_phantoms.md``): dense median and completeness better on every one; against the authors'
    SfM of the real clips sinus-seq381-part1 1.19 -> 1.17 %, sinus-seq35 0.84 -> 0.65 % of the
    path."""

    flow_refine_blur_px: float = 1.5
    """Gaussian smoothing (px) of the frames for ``flow_refine_gain`` (sensor noise)."""

    flow_fill_masked_px: float = 3.0
    """Fill the pixels outside each frame's mask (the edge of the field of view, the holes of the
    specular highlights) with a smooth extension of the tissue before the optical flow, at this
    finest smoothing (px; 0 = off). Those edges stay put while the tissue moves and pull the
    flow of weak texture towards zero. Measured against the truth of the realistic phantoms
    (``scripts/bench_flow_truth.py``): flow steps off by more than 3 px 30 -> 5 % (procedural
    airway), SfM camera centres 0.90 -> 0.34 mm (procedural airway), 0.68 -> 0.24 mm (nasal);
    against the original authors' SfM of the real sinus clips 1.17 -> 1.19 % (seq381-part1)
    and 0.76 -> 0.84 % (seq35) of the path."""

    flow_anchor_lk_px: int = 0
    """Re-align each point of a flow track two or more steps old to the track's first keypoint by
    Lucas-Kanade with a window of this many px (0 = off): frame-to-frame flow adds up each step's
    error along a track, the first keypoint does not (see :mod:`pipeline.sfm.flow`). Measured at
    11 px, one run each: realistic phantoms (real airway / demo anatomy / nasal / nasal patches)
    SfM camera centres 0.195 / 0.344 / 0.241 / 0.192 -> 0.143 / 0.332 / 0.147 / 0.215 mm; real
    clips against the authors' SfM: seq381-part1 64/64 in one model at 1.19 % of the path -> 59 in
    the largest (of 3 fragments) at 1.10 %, seq35 0.84 -> 0.87 %. Off by default: on real video
    it ends the tracks that hold the scope's turn together."""

    flow_anchor_max_shift_px: float = 1.5
    """A tracked point that the re-alignment to its first keypoint moves further than this (px)
    ends its track (the track drifted, or the patch changed too much to say)."""

    flow_anchor_renew: bool = False
    """With ``flow_anchor_lk_px``: a point the re-alignment moves further than
    ``flow_anchor_max_shift_px`` (or loses) keeps its chained flow position and its track, and is
    anchored anew in that frame, instead of ending the track (the scope turns, the first patch
    no longer looks like the tissue, yet the track is what holds the model together). Measured
    at 11 px, one run each: realistic phantoms (real airway / demo anatomy / nasal / nasal
    patches) SfM camera centres 0.195 / 0.344 / 0.241 / 0.192 (default) -> 0.219 / 0.359 / 0.160 /
    0.123 mm; seq381-part1 64/64 in one model at 1.19 -> 1.15 % of the path, seq35 0.84 ->
    0.80 %. Off by default: mixed on the phantoms, within a few hundredths of a percent on
    the real clips."""

    min_fragment_frames: int = 5
    """Keep every model of at least this many registered keyframes as a fragment."""

    quadratic_overlap: bool = False
    """Also match keyframes 2^k apart (COLMAP's default True). Off: a forward-moving scope
    sees a frame 16 or 32 steps ahead from far away, and those long pairs add few inliers."""

    min_num_matches: int = 15
    """Fewest inlier matches for an image pair to count in mapping."""

    init_min_tri_angle_deg: float = 4.0
    """Smallest triangulation angle of the initial pair (COLMAP default 16; a tube's forward
    motion rarely gives more)."""

    init_max_forward_motion: float = 0.99
    """Largest allowed forward component of the initial pair's baseline (default 0.95)."""

    min_tri_angle_deg: float = 1.0
    """Smallest triangulation angle of a new 3-D point and of filtered points."""

    abs_pose_min_num_inliers: int = 20
    """Fewest 2D-3D inliers to register a new image."""

    final_ba: bool = True
    """After mapping, refine every kept model once more: drop the observations that reproject
    farther than ``final_max_error_px``, then a global bundle adjustment with a Cauchy loss of
    scale ``final_loss_scale_px`` (COLMAP's own last global BA uses a squared loss on
    observations up to 4 px). Camera centres vs the original authors' SfM of the real sinus clips
    (``scripts/bench_real_sfm.py``): sinus-seq381-part1 1.24 -> 1.17 % of the path, sinus-seq35
    0.89 -> 0.76 %; vs the truth of the 40-frame realistic phantom (seeds 0 / 1 / 2) 0.53 / 0.57
    / 1.87 -> 0.45 / 0.46 / 1.79 mm, textured phantom (seeds 0 / 1) 0.023 / 0.018 -> 0.019 /
    0.011 mm."""

    final_max_error_px: float = 1.0
    """``final_ba``: largest reprojection error (px of the keyframes) of an observation kept for
    the final bundle adjustment; a point left with fewer than two observations is dropped."""

    final_loss_scale_px: float = 1.0
    """``final_ba``: scale of the Cauchy loss (px): residuals above it count less than squared."""

    refine_intrinsics: bool = False
    """Refine focal length and principal point in bundle adjustment (self-calibration drifts
    in tubes; keep the calibration fixed)."""

    random_seed: int = 0
    """Seed of COLMAP's RANSAC and mapper."""

    num_threads: int = 2
    """Threads for extraction, matching and mapping (-1 = all cores); used only when
    ``deterministic`` is off."""

    deterministic: bool = True
    """Extract features, match and map on one thread, so that the same frames give
    bit-identical poses and a rerun or a resumed run reproduces a run. Threaded extraction
    numbers the images in the order the threads finish, threaded CPU matching now and then
    loses matches of one image's pairs, and threaded bundle adjustment sums in a varying order.
    False: everything with ``num_threads``."""
