"""Dense stage: plane-sweep MVS (torch) or COLMAP PatchMatch, fusion, clean-up, Poisson surface."""

# OMP_WAIT_POLICY=PASSIVE (spinning OpenMP waits made torch 4-10x slower on a shared 2-core
# machine) is set once, in pipeline/__init__.py, which Python runs before this module.

from pipeline.dense.config import DenseConfig  # noqa: E402
from pipeline.dense.stage import DenseResult, run  # noqa: E402

__all__ = ["DenseConfig", "DenseResult", "run"]
