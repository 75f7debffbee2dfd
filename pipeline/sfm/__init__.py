"""SfM stage: pycolmap SIFT with masks, sequential matching, incremental mapping."""

from pipeline.sfm.config import SfmConfig
from pipeline.sfm.stage import SfmResult, run

__all__ = ["SfmConfig", "SfmResult", "run"]
