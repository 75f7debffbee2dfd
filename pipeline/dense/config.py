"""Configuration of the ``dense`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DenseConfig:
    """Multi-view stereo, fusion, clean-up and surface reconstruction."""

    backend: str = "auto"
    """'auto' (COLMAP PatchMatch where pycolmap has CUDA, else torch plane sweep), 'colmap' or 'torch'."""
