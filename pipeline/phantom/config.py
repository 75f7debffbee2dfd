"""Configuration of the endoscopy phantom."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class AirwayConfig:
    """Procedural airway: a bent, tapering open tube (optionally one bifurcation), in mm."""

    length_mm: float = 120.0
    """Centreline length of the tube (parent + child for a bifurcation), mm."""
    entry_radius_mm: float = 9.0
    """Nominal lumen radius at the entry, mm."""
    deep_radius_mm: float = 6.0
    """Nominal lumen radius at the deep end, mm."""
    radius_variation: float = 0.12
    """Relative amplitude of the smooth radius variation along the tube (0..0.5)."""
    ellipticity: float = 0.10
    """Relative amplitude of the elliptic cross-section (0 = circular)."""
    bump_amplitude: float = 0.04
    """Relative amplitude of the low-order angular bumps of the cross-section."""
    ring_amplitude_mm: float = 0.15
    """Height of the cartilage-like ridges (0 = none), mm."""
    ring_spacing_mm: float = 4.0
    """Spacing of the cartilage-like ridges, mm."""
    bend_mm: float = 25.0
    """Lateral displacement of the deep end from the straight line (the bend), mm."""
    bifurcation: bool = False
    """Split into two child branches (carina) at ``bifurcation_at`` of the length."""
    bifurcation_at: float = 0.65
    """Fraction of the length at which the tube bifurcates (0..1)."""
    bifurcation_angle_deg: float = 70.0
    """Angle between the two child branches, degrees."""
    bifurcation_blend_mm: float = 2.0
    """Smooth-union blend radius at the carina, mm."""
    target_triangles: int = 60_000
    """Approximate number of triangles of the mesh (registration tests use ~300k)."""
    centerline_step_mm: float = 0.5
    """Arc-length step of the output centreline, mm."""


@dataclass
class NasalConfig:
    """Procedural nasal cavity (one side, septum to lateral wall, with the nasopharynx), in mm."""

    length_mm: float = 65.0
    """From the nostril end to the choana (where the septum ends), mm."""
    height_mm: float = 44.0
    """From the floor of the nose to the roof (the olfactory cleft), mm."""
    floor_width_mm: float = 15.0
    """Septum to lateral wall at the floor, mm."""
    cleft_width_mm: float = 4.0
    """Septum to lateral wall at the roof (olfactory cleft), mm."""
    meatus_mm: float = 4.0
    """Width of the common meatus: septum to the medial face of every turbinate, mm."""
    inferior_y_mm: float = 8.5
    """Height of the inferior turbinate's axis above the floor, mm."""
    inferior_radius_mm: float = 4.0
    """Radius of the inferior turbinate, mm."""
    middle_y_mm: float = 21.5
    """Height of the middle turbinate's axis, mm."""
    middle_radius_mm: float = 3.6
    """Radius of the middle turbinate, mm."""
    superior_y_mm: float = 32.5
    """Height of the superior turbinate's axis, mm."""
    superior_radius_mm: float = 2.3
    """Radius of the superior turbinate, mm."""
    droop_mm: float = 1.0
    """Drop of each turbinate's axis from its anterior to its posterior end, mm."""
    nasopharynx_y_mm: float = 16.0
    """Height of the nasopharynx's centre, mm."""
    nasopharynx_radii_mm: list[float] = field(default_factory=lambda: [15.0, 14.0, 12.0])
    """Semi-axes (lateral, vertical, posterior) of the ellipsoidal nasopharynx, mm."""
    blend_mm: float = 1.0
    """Smooth-union blend radius where walls meet, mm."""
    relief_mm: float = 0.2
    """Amplitude of the smooth random relief of the walls, mm."""
    relief_scale_mm: float = 6.0
    """Size of the relief's bumps, mm."""
    voxel_mm: float = 0.4
    """Grid step of the implicit surface (marching cubes), mm; sets the mesh resolution."""
    path_clearance_mm: float = 2.0
    """The designed endoscope path keeps at least this distance from every wall, mm."""


@dataclass
class PathConfig:
    """Camera path along the centreline (or read from a file)."""

    path_file: str = ""
    """Optional camera path: .npy or text (M,3) points in mm, entry first ('' = the centreline)."""
    start_mm: float = 10.0
    """Arc length along the path where the first frame is taken, mm."""
    length_mm: float = 30.0
    """Arc length travelled from the first to the last frame (0 = to the end minus ``end_margin_mm``), mm."""
    end_margin_mm: float = 25.0
    """Distance kept from the deep end of the path, mm."""
    lateral_offset: float = 0.25
    """Amplitude of the smooth lateral offset from the centreline, fraction of the local radius."""
    offset_wavelength_mm: float = 40.0
    """Wavelength of the lateral offset along the path, mm."""
    look_ahead_mm: float = 12.0
    """The optical axis points at the path point this far ahead (looks roughly forward), mm."""
    view_wander_deg: float = 6.0
    """Amplitude of the smooth deviation of the viewing direction from forward, degrees."""
    roll_deg: float = 20.0
    """Amplitude of the smooth roll about the optical axis, degrees."""
    jitter_mm: float = 0.02
    """Standard deviation of the per-frame position jitter (hand tremor), mm."""
    jitter_deg: float = 0.15
    """Standard deviation of the per-frame rotation jitter, degrees."""
    air_path: bool = False
    """Design the path through the enclosed air of the mesh (max-clearance route from the first mesh
    file's end, :func:`pipeline.phantom.nasal.air_path`) instead of its centreline: for meshes that
    are not tubes (the nasal patches). Keeps ``min_clearance_mm`` (at least 1 mm)."""
    min_clearance_mm: float = 0.0
    """Shrink the lateral offsets until every camera centre is at least this far from the wall
    (besides 40 % of the local radius), mm; the nasal preset uses 1.5."""


@dataclass
class EndoscopeConfig:
    """Endoscope camera intrinsics, light and sensor."""

    frames: int = 60
    """Number of frames rendered along the path."""
    width: int = 320
    """Image width, px."""
    height: int = 256
    """Image height, px."""
    model: str = "PINHOLE"
    """Camera model: 'PINHOLE' or 'OPENCV_FISHEYE' (equidistant with k1..k4)."""
    fov_deg: float = 100.0
    """Field of view across the circular field of view (edge to edge through the centre), degrees."""
    fisheye_k: list[float] = field(default_factory=lambda: [-0.02, 0.004, -0.001, 0.0])
    """OpenCV fisheye distortion k1..k4 (used when ``model`` is OPENCV_FISHEYE)."""
    fov_circle_fraction: float = 0.98
    """Radius of the circular field of view as a fraction of half the shorter image side (> 1 clips the circle)."""
    fps: float = 25.0
    """Frame rate of ``video.mp4``, frames/s."""
    light_power: float = 1.0
    """Light intensity at 10 mm (before exposure), relative."""
    light_falloff_offset_mm: float = 1.0
    """Softening distance of the 1/r^2 falloff: I / (r^2 + offset^2), mm."""
    auto_exposure: bool = True
    """Scale each frame so that its bright percentile reaches ``exposure_target`` (as endoscopes do)."""
    exposure_target: float = 0.85
    """Target value (0..1) of the 98th percentile of the brightest channel under auto exposure (linear)."""
    ambient: float = 0.02
    """Ambient light level (0..1)."""
    specular: float = 0.25
    """Specular highlight strength (Blinn-Phong, 0 = none)."""
    shininess: float = 40.0
    """Blinn-Phong exponent of the specular highlights."""
    vignetting: float = 0.35
    """Brightness loss at the edge of the circular field of view (0..1)."""
    noise_sigma: float = 0.01
    """Sensor noise standard deviation (0..1 of full scale)."""
    gamma: float = 2.2
    """Display gamma applied to linear intensity."""
    wet_specular: float = 0.0
    """Strength of the sharp wet-mucosa highlight lobe (Blinn-Phong on the bump-mapped normal,
    white; 0 = none). Computed per pose from the tip light, so highlights move with the light."""
    wet_shininess: float = 400.0
    """Blinn-Phong exponent of the wet lobe (high: small bright blobs)."""
    motion_blur: float = 0.0
    """Shutter open time as a fraction of the frame interval: each pixel is averaged along its image
    motion from the previous pose over this fraction (0 = sharp; a post-filter from the true depth)."""
    motion_blur_samples: int = 5
    """Samples along the motion of each pixel for ``motion_blur``."""
    optical_blur_px: float = 0.0
    """Standard deviation of the Gaussian point-spread function of the optics, px (0 = none)."""
    sharpen: float = 0.0
    """Edge enhancement of the video processor: unsharp-mask amount in display space (0 = none)."""
    sharpen_sigma_px: float = 1.0
    """Radius (Gaussian standard deviation) of the unsharp mask, px."""
    video_crf: int = 16
    """H.264 constant rate factor of ``video.mp4`` (higher = stronger compression; endoscope
    recorders typically 20..28)."""


@dataclass
class TextureConfig:
    """Procedural 3-D mucosa texture (a function of the surface point, consistent across frames)."""

    base_rgb: list[float] = field(default_factory=lambda: [0.75, 0.24, 0.17])
    """Mean albedo of the mucosa (linear RGB, 0..1)."""
    blotch_scale_mm: float = 6.0
    """Size of the large blotches, mm."""
    blotch_strength: float = 0.35
    """Relative albedo variation of the blotches."""
    detail_scale_mm: float = 1.2
    """Size of the medium detail, mm."""
    detail_strength: float = 0.30
    """Relative albedo variation of the medium detail."""
    speckle_scale_mm: float = 0.35
    """Size of the fine speckle, mm."""
    speckle_strength: float = 0.18
    """Relative albedo variation of the fine speckle."""
    vessel_scale_mm: float = 4.0
    """Spacing of the vessel-like lines, mm."""
    vessel_width: float = 0.06
    """Relative width of the vessel lines (fraction of the noise range)."""
    vessel_strength: float = 0.45
    """Darkening/reddening of the vessels (0..1)."""
    vessel_sparsity: float = 0.0
    """Fraction of the surface where vessels are faded out by a large-scale mask (0 = vessels
    everywhere, 0.7 = sparse vessels on 30 % of the surface)."""
    bump_scale_mm: float = 0.8
    """Size of the micro-relief of the wet mucosa that breaks the highlights into blobs, mm."""
    bump_strength: float = 0.0
    """Slope of the micro-relief (normal tilt in radians per unit noise slope, 0 = smooth); only the
    wet highlights see it (the diffuse shading of a smooth mucosa barely shows it)."""


@dataclass
class CtVolumeConfig:
    """Synthetic CT volume whose -400 HU iso-surface is the airway wall."""

    voxel_mm: float = 0.5
    """Isotropic voxel size, mm."""
    body_thickness_mm: float = 12.0
    """Soft tissue around the airway: the body surface is this far from the wall, mm."""
    air_margin_mm: float = 4.0
    """Air outside the body included in the volume, mm."""
    air_hu: float = -1000.0
    """Air, HU."""
    tissue_hu: float = 40.0
    """Soft tissue, HU."""
    bone_hu: float = 700.0
    """Bone (cartilage-like rings / a rod behind the airway), HU."""
    bone_depth_mm: float = 4.0
    """Bone sits this far from the airway wall inside the tissue, mm."""
    bone_thickness_mm: float = 2.0
    """Thickness of the bone layer, mm."""
    transition_mm: float = 0.75
    """Partial-volume ramp: HU rises linearly from -400 at the wall to tissue over this distance, mm."""
    noise_hu: float = 15.0
    """Standard deviation of the image noise, HU."""


@dataclass
class PhantomConfig:
    """Digital phantom: anatomy, camera path, endoscope and CT volume."""

    seed: int = 0
    """Random seed; the same seed gives the same phantom bit for bit."""
    anatomy: str = "airway"
    """Procedural anatomy when no mesh is given: 'airway' (a tube) or 'nasal' (the nasal cavity)."""
    airway: AirwayConfig = field(default_factory=AirwayConfig)
    """Procedural airway (ignored when a mesh is given)."""
    nasal: NasalConfig = field(default_factory=NasalConfig)
    """Procedural nasal cavity (``anatomy: nasal``)."""
    path: PathConfig = field(default_factory=PathConfig)
    """Camera path."""
    endoscope: EndoscopeConfig = field(default_factory=EndoscopeConfig)
    """Camera, light and sensor."""
    texture: TextureConfig = field(default_factory=TextureConfig)
    """Mucosa texture."""
    ct: CtVolumeConfig = field(default_factory=CtVolumeConfig)
    """CT volume."""
    write_video: bool = True
    """Write ``video.mp4`` (H.264 via imageio-ffmpeg) besides ``frames/``."""
    write_ct: bool = True
    """Write ``ct.nii.gz`` (the slowest output; tests of the video alone turn it off)."""
