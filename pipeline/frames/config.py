"""Configuration of the ``frames`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FramesConfig:
    """Keyframe selection, masking and undistortion."""

    max_frames: int = 200
    """Most keyframes (0 = no cap). Keyframes are chosen by view change (``min_view_change``);
    this only caps a long video, and a cap that leaves a view change above
    ``max_view_change`` between neighbouring keyframes logs a warning (the SfM track may break)."""

    min_view_change: float = 0.0002
    """Drop a frame whose view moved less than this fraction of the image width since the last
    kept frame (median optical flow inside the field of view, accumulated over frames): a frozen
    or stationary scope adds nothing, while a moving one keeps every frame needed for overlap
    (measured: consecutive real sinus frames at 30 fps move >= 0.0004 of the width)."""

    max_view_change: float = 0.12
    """Largest view change (fraction of the image width) between neighbouring keyframes that
    sequential matching is expected to bridge; ``max_frames`` that forces larger gaps warns."""

    stride: int = 0
    """Take every ``stride``-th frame before selection (0 = choose by motion and ``max_frames``)."""

    max_size_px: int = 640
    """Resize frames so that their longer side is at most this many pixels (0 = keep size)."""

    min_sharpness_ratio: float = 0.35
    """Drop frames whose sharpness (variance of the Laplacian inside the mask) is below this
    fraction of the median sharpness of the surrounding frames (0 = keep all)."""

    sharpness_window: int = 15
    """Number of neighbouring frames (odd) over which the median sharpness is taken."""

    min_motion_px: float = 0.15
    """Drop frames that moved less than this mean absolute difference (grey levels of a 64 px
    thumbnail) since the previous kept frame: a stationary scope adds nothing."""

    name_format: str = "{index:05d}"
    """Names of frames read from a video (``index`` = 0-based frame number in the file; the
    phantom names its frames the same way);
    frames read from a folder keep their file stem."""

    undistort_keep_fov: bool = True
    """When undistorting, lower the focal length so that the whole field of view stays in the
    frame (a fisheye's periphery would be cut off at the original focal length)."""

    detect_fov: bool = True
    """Detect the circular field of view (dark border) when no mask image is given."""

    fov_threshold: float = 20.0
    """Grey level (0..255) below which a border-connected pixel of the mean frame is outside
    the field of view."""

    fov_erode_px: int = 3
    """Erode the field-of-view mask by this many pixels (of the output size)."""

    mask_specular: bool = True
    """Mask specular highlights (bright, unsaturated blobs)."""

    specular_value: float = 235.0
    """Minimum brightness (HSV value, 0..255) of a specular pixel."""

    specular_max_saturation: float = 40.0
    """Maximum saturation (HSV, 0..255) of a specular pixel."""

    specular_dilate_px: int = 4
    """Dilate specular blobs by this many pixels (of the output size)."""

    specular_min_area_px: int = 4
    """Ignore specular blobs smaller than this many pixels (noise)."""
