"""endorecon: endoscopic reconstruction post-processing.

Monoscopic endoscope video -> keyframes -> SfM -> dense multi-view stereo -> registration to the
patient's CT (similarity ICP over a covariance tree) -> error maps and a report.
"""

import os as _os

# Spinning OpenMP workers (torch, Open3D) slow everything down on a loaded or small machine
# (torch 4-10x slower on a shared 2-core machine); this must be set before either library loads,
# and every module of the package runs this file first, so it is set here only.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("endorecon")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
