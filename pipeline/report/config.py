"""Configuration of the ``report`` stage."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ReportConfig:
    """Error maps, statistics, plots and the HTML report."""

    max_distance_mm: float = 5.0
    """Distances are capped at this value (mm) in coverage maps and colour scales."""
