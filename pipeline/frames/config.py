"""Configuration of the ``frames`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class FramesConfig:
    """Keyframe selection, masking and undistortion."""

    max_frames: int = 60
    """Target number of keyframes (0 = keep every frame that passes the sharpness test)."""
