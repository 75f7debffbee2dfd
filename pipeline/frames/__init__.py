"""Frames stage: keyframes, field-of-view and specular masks, undistorted PINHOLE camera."""

from pipeline.frames.config import FramesConfig
from pipeline.frames.stage import FramesResult, run

__all__ = ["FramesConfig", "FramesResult", "run"]
