"""Configuration of the ``register`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RegisterConfig:
    """Similarity ICP of the reconstruction to the CT mesh."""

    max_iterations: int = 100
    """Maximum fine ICP iterations."""
