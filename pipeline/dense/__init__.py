"""Dense stage: plane-sweep MVS (torch) or COLMAP PatchMatch, fusion, clean-up, Poisson surface."""

import os as _os

# OpenMP threads that spin while waiting make torch 4-10x slower on a shared 2-core machine;
# passive waiting costs nothing when the cores are free. Only effective if set before torch /
# Open3D load their OpenMP runtime, hence here.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from pipeline.dense.config import DenseConfig  # noqa: E402
from pipeline.dense.stage import DenseResult, run  # noqa: E402

__all__ = ["DenseConfig", "DenseResult", "run"]
