"""endorecon: endoscopic reconstruction post-processing.

Monoscopic endoscope video -> keyframes -> SfM -> dense multi-view stereo -> registration to the
patient's CT (similarity ICP over a covariance tree) -> error maps and a report.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("endorecon")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
