"""The ``register`` stage: similarity ICP of the reconstruction to the CT mesh.

Array API: :func:`register_points` -> :class:`Registration`; stage API: :func:`run`.
"""

from pipeline.register.api import Registration, landmark_transform, register_points
from pipeline.register.config import RegisterConfig
from pipeline.register.stage import RegisterResult, run

__all__ = ["RegisterConfig", "Registration", "RegisterResult", "landmark_transform", "register_points", "run"]
