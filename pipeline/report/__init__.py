"""The ``report`` stage: error maps against the CT, statistics, PNG plots and ``report.html``.

Public API:
    - :func:`run` -- the stage (``pipeline.report.stage.run``).
    - :func:`errormap` / :class:`ErrorMap` -- signed point-to-CT distances and CT coverage as arrays.
    - :func:`distance_metrics` / :func:`coverage_metrics` -- the numbers ``metrics.json`` reports.
"""

from __future__ import annotations

from pipeline.report.config import ReportConfig
from pipeline.report.errormap import SIGN_CONVENTION, ErrorMap, errormap
from pipeline.report.stage import ReportResult, run
from pipeline.report.stats import coverage_metrics, distance_metrics

__all__ = ["ReportConfig", "ErrorMap", "errormap", "ReportResult", "run", "SIGN_CONVENTION",
           "distance_metrics", "coverage_metrics"]
