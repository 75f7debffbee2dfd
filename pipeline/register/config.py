"""Configuration of the ``register`` stage."""

from __future__ import annotations

from dataclasses import dataclass, field, replace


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

    # --- search with camera centres (pipeline.register.search.camera_search) ---------------
    search_positions: int = 12000
    """Most interior CT positions tried for the cameras' centroid (the grid coarsens to fit). A
    narrow lumen (a 3 mm nasal meatus) needs positions ~2 mm apart: the depths along grazing
    rays change by several mm within one grid step, and the true pose's neighbours on a
    coarser grid score like noise."""

    search_cube_cells: int = 12
    """Cube-map cells per face side of the per-position depth tables (6 n^2 directions)."""

    search_directions: int = 120
    """Directions tried for the cameras' mean viewing direction (Fibonacci sphere)."""

    search_rolls: int = 18
    """Rolls about the viewing direction tried for each direction."""

    search_rays: int = 12
    """Rays (cloud points spread over the view) scoring every hypothesis on the depth tables."""

    search_rays_fine: int = 48
    """Rays of the exact re-scoring of the best ``search_keep`` hypotheses."""

    search_log_tolerance: float = 0.1
    """Tolerance of a ray's log scale around the hypothesis' median (0.1 = 10 %)."""

    search_rim_shift: float = 0.0
    """When > 0, the search's rays are cast only towards points off the view's rim: points whose
    neighbours' centroid lies more than this many times their mean distance away along the
    surface (one-sided neighbourhoods), and their neighbours, are left out
    (:func:`pipeline.register.search.interior`). 0: rays spread over the whole view (the first
    search; ``search_retry_rim_shift`` for the second)."""

    search_keep: int = 8000
    """Hypotheses kept from the table scoring for the exact ray re-scoring."""

    search_climb: int = 2000
    """Hypotheses (best by exact rays) improved by random hill climbing off the grid."""

    search_climb_rounds: int = 8
    """Rounds of that hill climbing (one perturbation per hypothesis and round)."""

    search_verify: int = 300
    """Hypotheses refined together by a short trimmed ICP and checked for the camera path's free space."""

    search_verify_table: int = 300
    """Beside the climbed hypotheses, the best table hypothesis of each of this many distinct
    positions (in the table's order) goes straight to the batched ICP, unclimbed (the first
    search; ``search_retry_verify_table`` for the second; not used with a prior, where its
    effect has not been measured). The ICP corrects a grid step that the exact rays
    cannot (``benchmarks/register.md``: on the closed nasal phantom 77 -> 78 of 82 observable
    views within 0.5 mm, the real airway and the nasal patches identical view for view, for
    about 0.6-1 s more per view)."""

    search_icp_iterations: int = 8
    """Iterations of that batched ICP."""

    search_verify_points: int = 300
    """Cloud points of that batched ICP."""

    search_distinct_fraction: float = 0.05
    """Starts closer than this fraction of the cloud's RMS radius (RMS over the cloud) are one."""

    search_starts: int = 12
    """Distinct starts refined by ICP (the runner-up gives the margin)."""

    search_retry: bool = True
    """Without a prior: when the verdict fails on the fit itself (residuals, free space, margin,
    convergence; on observability alone too with ``search_retry_on_weak``), search once more
    with the ``search_retry_*`` settings and another seed, and judge the best start of both
    searches."""

    search_retry_on_weak: bool = True
    """Also search once more when the verdict fails on observability alone: a narrow lumen's
    wrong pose can fit as well as a weakly observable true one."""

    search_retry_directions: int = 240
    """The second search's viewing directions (``search_directions``)."""

    search_retry_rolls: int = 24
    """The second search's rolls per direction (``search_rolls``)."""

    search_retry_keep: int = 16000
    """The second search's hypotheses kept from the table scoring (``search_keep``)."""

    search_retry_log_tolerance: float = 0.15
    """The second search's log-scale tolerance (``search_log_tolerance``): wider, for a view whose
    true pose the table, a few mm and degrees off, scores at the edge of the first's."""

    search_retry_rim_shift: float = 0.45
    """The second search's ``search_rim_shift``: its rays avoid the view's rim. Rays along the
    rim's directions slip past the end of an open CT patch or graze the wall that bounds the view,
    so they find no wall, or another one, even at the true pose (up to 5 of the 12 table rays on
    the nasal patches' views). The second search runs where the first failed, so other rays
    make it a second, partly independent draw (``benchmarks/register.md``: nasal patches
    automatic 24 -> 25 of 28 observable views within 0.5 mm; the rim left out of both
    searches instead changed which views were found, not how many)."""

    search_retry_verify_table: int = 300
    """The second search's ``search_verify_table``. In a narrow slit a hypothesis 1.5-2 mm and
    9 deg from the truth (the table's nearest) fails the exact rays against wrong poses that
    agree by chance, and the hill climbing never starts from it; the ICP corrects such a grid
    step, and the verified fit then ranks it first (nasal patches 25 -> 27 of 28)."""

    prior_rotations: int = 500
    """Rotations sampled within the prior's rotation tolerance."""

    prior_verify: int = 100
    """With a prior: hypotheses verified by the batched ICP and the free-space test (the
    prior's neighbourhood needs fewer than the global search's ``search_verify``)."""

    prior_starts: int = 6
    """With a prior: distinct starts refined by ICP (``search_starts`` without one)."""

    prior_retry_starts: int = 6
    """With a prior: further distinct starts that the search keeps and that are refined only when
    the verdict on the best of the first ``prior_starts`` fails on the fit itself (residuals,
    free space, margin, convergence; not on observability alone); the best of all is then
    judged. A prior's search runs once (the second, finer search needs the whole lumen), so its
    misses come from a true basin ranked below the first starts (0 = off)."""

    init_tolerance_mm: float = 15.0
    """Prior (``--init`` / ``--landmarks``): largest position error of the prior (CT mm)."""

    init_tolerance_deg: float = 30.0
    """Prior: largest rotation error of the prior (degrees)."""

    init_tolerance_scale: float = 2.0
    """Prior: largest scale factor between the prior and the truth (>= 1)."""

    # --- which points are fitted ---------------------------------------------------------------
    fit_min_tri_angle_deg: float = 0.0
    """Fit only the dense points triangulated under at least this angle (degrees; the dense
    stage's ``tri_angle_deg``, the widest angle between the rays that agree on a point; 0 = every
    point). A narrow angle turns the SfM's relative pose errors into large depth errors, which
    bend the cloud; but the narrow-angle points are also the far wall down the lumen, which fixes
    the slide and roll. Off by default: at 8 deg the realistic real-airway phantom's camera
    centres end 0.46 mm from the truth instead of 2.98, the demo anatomy's 0.28 instead of 0.14
    and flagged (``benchmarks/phantom_accuracy.md``). Every point is still mapped and reported;
    clouds without the scalar (other PLYs, .npy, PCD) are fitted whole."""

    fit_min_fraction: float = 0.2
    """``fit_min_tri_angle_deg`` applies only when it leaves at least this fraction of the
    cloud; otherwise every point is fitted."""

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

    min_eig_ratio: float = 0.005
    """Observability: a result whose normalised 7x7 point-to-plane information matrix has a
    smallest/largest eigenvalue ratio below this is flagged (e.g. a view that slides along a
    straight lumen)."""

    assess_deformation_mm: float = 0.3
    """Allowance (CT mm) for smooth deformation the cloud cannot show (tissue motion, MVS bias),
    added in quadrature to the cloud's own noise for the expected residual."""

    assess_deformation_min_mm: float = 0.05
    """Smallest RMS deformation (mm) the predicted error assumes, however well the residuals
    fit (below it the CT surface's own error and the noise estimate hide it)."""

    assess_inlier_sigmas: float = 3.0
    """Inliers lie within this many expected residuals of the CT."""

    assess_max_rms_ratio: float = 1.5
    """A result whose inlier RMS exceeds this multiple of the expected residual fails."""

    assess_min_size_ratio: float = 3.0
    """The registered cloud's RMS radius must be at least this multiple of its expected residual:
    a cloud shrunk to the size of its own noise and deformation allowance fits any wall (a wrong
    scale 1 % of the true one fits better than the true pose). Endoscope views of 20-2000 mm^2
    are 6-80x at the default allowance."""

    assess_min_visible_fraction: float = 0.9
    """With camera centres: a result where fewer inliers are visible from a camera (no CT wall in
    between) fails."""

    lumen_min_camera_fraction: float = 0.75
    """Poses compete (the search's verification, the ranking of the refined starts, the margin)
    when at least this fraction of the camera centres lie in the CT lumen, their fit score scaled
    by the fraction. The verdict requires every camera in the lumen whatever this says. Below 1,
    a camera path that leaves an incomplete CT surface through a missing patch does not put the
    true pose out of the competition. Measured against 1 on 100 endoscope views per target
    (``benchmarks/register.md``): nasal patches automatic 21 -> 23 of 28 observable within
    0.5 mm, with a prior 27 -> 28; the real airway and the closed nasal phantom unchanged; false
    successes 0 either way."""

    assess_visibility_points: int = 1500
    """Inliers tested for visibility (evenly spread)."""

    assess_distinct_mm: float = 1.0
    """An alternative pose farther than this (RMS over the cloud, CT mm) is distinct: its fit
    gives the margin."""

    assess_min_margin: float = 0.05
    """With camera centres: the best pose's fit score (residual kernel x visible fraction) must
    beat the best distinct alternative (polished by the same refinement) by this fraction."""

    assess_barrier_fraction: float = 0.005
    """An alternative within the margin counts against it only when it lies in a minimum of its
    own: the fit score on the way to it dips below the lower of the two by at least this
    fraction. Without such a barrier it lies on the slope of the pose's own minimum, which the
    predicted error judges."""

    assess_barrier_step_mm: float = 0.5
    """Step (RMS over the points, CT mm) of that walk towards the alternative."""

    assess_polish_alternatives: int = 3
    """Best distinct alternatives polished by the refinement before the margin is taken."""

    refine_scale_range: float = 1.25
    """With camera centres: the refinement keeps the scale within this factor of its start's."""

    probe_modes: int = 2
    """Weakest directions of the fit probed for neighbouring minima after the refinement
    (a ring over in a tube, :mod:`pipeline.register.probe`; 0 = off)."""

    probe_steps_mm: list[float] = field(default_factory=lambda: [3.0, 6.0])
    """Displacements (RMS over the points, CT mm) of the probe starts along each direction, both signs."""

    probe_max_moves: int = 2
    """Times a better neighbouring minimum may take over before the probing stops."""

    assess_deformation_correlation_mm: float = 10.0
    """Correlation length (mm) assumed for that smooth deformation (how many independent
    patches of it a view averages)."""

    assess_deformation_confidence: float = 0.95
    """One-sided confidence of the upper bound on the deformation that the smooth part of the
    residuals allows (the predicted error uses that bound)."""

    assess_stationary_mm: float = 0.25
    """A refinement from the result (the fine ICP on up to ``refine_points`` of its points) must
    not move it farther than this (RMS over the points, CT mm): a pose that is not at a minimum
    of the fit is no result, however well its residuals look (0 = off)."""

    assess_max_predicted_error_mm: float = 0.5
    """A result whose predicted error (deformation allowance along the weakest direction of the
    fit) exceeds this fails as weakly observable: the accuracy a success claims (mm). The
    prediction is not an upper bound: on 46 real-airway views one was 0.72 mm off at 0.77
    predicted (benchmarks/register.md)."""

    def retry_search(self) -> "RegisterConfig":
        """These settings with the ``search_retry_*`` values in place of the first search's."""
        return replace(self, search_directions=self.search_retry_directions, search_rolls=self.search_retry_rolls,
                       search_keep=self.search_retry_keep, search_log_tolerance=self.search_retry_log_tolerance,
                       search_rim_shift=self.search_retry_rim_shift, search_verify_table=self.search_retry_verify_table)
