"""Dense stage: plane-sweep MVS (torch) or COLMAP PatchMatch, fusion, clean-up, Poisson surface."""

from pipeline.dense.config import DenseConfig
from pipeline.dense.stage import DenseResult, run

__all__ = ["DenseConfig", "DenseResult", "run"]
