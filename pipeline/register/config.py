"""Configuration of the ``register`` stage."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class RegisterConfig:
    """Similarity ICP of the reconstruction to the CT mesh."""

    max_iterations: int = 100
    """Maximum fine ICP iterations (on the fine subsample; a few full-resolution ones follow)."""

    method: str = "point_to_plane"
    """Error metric of the refine and fine stages: 'point_to_plane' or 'point_to_point' (the
    coarse search always uses point-to-point, whose basin is wider)."""

    estimate_scale: bool = True
    """Estimate the scale (similarity ICP); False keeps the initial scale (rigid ICP)."""

    min_scale: float = 1e-4
    """Smallest admissible scale (CT mm per cloud unit); a result outside the range fails."""

    max_scale: float = 1e4
    """Largest admissible scale (CT mm per cloud unit)."""

    # --- automatic initialisation -------------------------------------------------------------
    positions: int = 16
    """Candidate placements of the cloud's centre on the CT surface (farthest-point samples)."""

    roll_samples: int = 4
    """Rotations about the cloud's main axis tried at each placement (for each axis direction)."""

    so3_samples: int = 6
    """Extra rotations, spread uniformly over SO(3), tried at each placement."""

    scale_factors: list[float] = field(default_factory=lambda: [0.8, 1.0, 1.25])
    """Multipliers of the thickness-based scale estimate tried at each placement."""

    coarse_points: int = 300
    """Cloud points used by the first coarse round (random subsample)."""

    coarse_iterations: int = 6
    """Point-to-point ICP iterations of the first coarse round (every candidate)."""

    coarse_keep: int = 12
    """Candidates kept after the first coarse round for the second."""

    coarse2_points: int = 1000
    """Cloud points of the second coarse round."""

    coarse2_iterations: int = 12
    """ICP iterations of the second coarse round."""

    refine_candidates: int = 3
    """Distinct candidates refined before the fine stage (the runner-up gives the margin)."""

    refine_points: int = 3000
    """Cloud points of the refine stage."""

    refine_iterations: int = 25
    """ICP iterations of the refine stage."""

    trim_fraction: float = 0.7
    """Fraction of matches (smallest distances) kept by the coarse and refine stages."""

    # --- fine stage ----------------------------------------------------------------------------
    fine_points: int = 20000
    """Cloud points of the fine stage before the full-resolution iterations (0 = all)."""

    full_iterations: int = 3
    """Full-resolution iterations after the fine stage converged on its subsample."""

    inlier_sigma: float = 3.0
    """Inlier threshold in robust standard deviations of the core residuals."""

    max_distance_mm: float = 0.0
    """Hard cap on the match distance in CT mm (0 = no cap)."""

    rotation_tol_deg: float = 1e-3
    """Convergence: rotation change of one iteration below this (degrees) ..."""

    translation_tol: float = 1e-5
    """... and the motion of the cloud's points below this fraction of its RMS radius."""

    threads: int = 0
    """Threads of the closest-point queries (0 = all cores)."""

    seed: int = 0
    """Random seed of subsampling and SO(3) samples (results are deterministic)."""

    # --- failure detection ---------------------------------------------------------------------
    min_inlier_fraction: float = 0.5
    """A result with fewer inliers than this fraction of the cloud fails."""

    max_relative_rms: float = 0.02
    """A result whose inlier RMS exceeds this fraction of the cloud's RMS radius fails."""

    min_margin: float = 0.1
    """A result whose trimmed residual is not at least this fraction better than the best
    distinct alternative fails (ambiguous fit, e.g. a featureless tube)."""
