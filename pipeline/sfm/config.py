"""Configuration of the ``sfm`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SfmConfig:
    """pycolmap feature extraction, sequential matching and incremental mapping."""

    min_registered_fraction: float = 0.5
    """Fail the stage when fewer than this fraction of keyframes is registered (0..1)."""
