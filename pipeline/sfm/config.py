"""Configuration of the ``sfm`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SfmConfig:
    """pycolmap feature extraction, sequential matching and incremental mapping."""

    min_registered_fraction: float = 0.5
    """Fail the stage when fewer than this fraction of keyframes is registered (0..1)."""

    max_num_features: int = 8192
    """Most SIFT features per image."""

    sift_peak_threshold: float = 0.004
    """SIFT detection threshold (COLMAP default 0.0067); lower finds more features on the
    weak texture of mucosa."""

    sequential_overlap: int = 10
    """Match each keyframe with this many following keyframes."""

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

    refine_intrinsics: bool = False
    """Refine focal length and principal point in bundle adjustment (self-calibration drifts
    in tubes; keep the calibration fixed)."""

    random_seed: int = 0
    """Seed of COLMAP's RANSAC and mapper."""

    num_threads: int = 2
    """Threads for extraction, matching and mapping (-1 = all cores)."""

    deterministic: bool = True
    """Extract features and map on one thread (matching stays threaded), so that the same
    frames give bit-identical poses and a rerun or a resumed run reproduces a run. Threaded
    extraction numbers the images in the order the threads finish, and threaded bundle
    adjustment sums in a varying order. False: everything with ``num_threads``."""
