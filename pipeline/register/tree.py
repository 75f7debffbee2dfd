"""The closest-point engine of the registration: ``pipeline.spatial.CovarianceTree``."""

from __future__ import annotations

import numpy as np


def build_tree(vertices: np.ndarray, faces: np.ndarray):
    """``CovarianceTree`` over a triangle mesh (vertices in mm, float64; faces int64)."""
    from pipeline.spatial import CovarianceTree

    return CovarianceTree(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64))
