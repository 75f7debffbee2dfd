"""Configuration of the ``ct`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class CtConfig:
    """CT target: a mesh file or a volume turned into the airway surface."""

    units: str = "mm"
    """Units of a mesh input: 'mm', 'cm' or 'm' (volumes carry their own spacing in mm)."""
