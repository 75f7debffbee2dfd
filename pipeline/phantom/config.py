"""Configuration of the endoscopy phantom."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PhantomConfig:
    """Digital phantom: anatomy, camera path, endoscope and CT volume."""

    seed: int = 0
    """Random seed; the same seed gives the same phantom bit for bit."""
