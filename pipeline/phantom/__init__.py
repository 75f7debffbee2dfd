"""Endoscopy digital phantom: procedural or mesh airway, rendered video, CT volume, ground truth.

Public API (imported lazily so that the ``endorecon phantom`` command stays cheap to import)::

    from pipeline.phantom import run, load_ground_truth, make_airway, load_airway_mesh
    res = run(PhantomConfig(seed=1), out_dir=Path("phantom"))
    gt = load_ground_truth("phantom")       # poses (mm), depth maps, masks, intrinsics
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "run": "pipeline.phantom.generate",
    "load_ground_truth": "pipeline.phantom.generate",
    "PhantomResult": "pipeline.phantom.generate",
    "GroundTruth": "pipeline.phantom.generate",
    "make_airway": "pipeline.phantom.anatomy",
    "load_airway_mesh": "pipeline.phantom.anatomy",
    "compute_centerline": "pipeline.phantom.anatomy",
    "Airway": "pipeline.phantom.anatomy",
    "PhantomConfig": "pipeline.phantom.config",
    "AirwayConfig": "pipeline.phantom.config",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'pipeline.phantom' has no attribute {name!r}")
