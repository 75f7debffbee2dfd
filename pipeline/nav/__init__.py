"""Navigation interop: tracker poses in (metric scale, registration prior).

Modules: :mod:`pipeline.nav.stage` (the ``tracker`` stage, ``run``), :mod:`pipeline.nav.fit`
(robust similarity of SfM to tracked cameras), :mod:`pipeline.nav.match` (pairing by frame index
or interpolated timestamps), :mod:`pipeline.nav.tracker_io` (pose CSV and 4x4 files). Only the
config is imported here, so that reading the configuration stays light.
"""

from pipeline.nav.config import TrackerConfig

__all__ = ["TrackerConfig"]
