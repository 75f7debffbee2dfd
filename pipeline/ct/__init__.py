"""The ``ct`` stage: CT mesh or volume -> cleaned airway surface in mm (normals into the lumen)."""

from pipeline.ct.config import CtConfig
from pipeline.ct.mesh_io import load_ct_mesh
from pipeline.ct.stage import CtResult, run

__all__ = ["CtConfig", "CtResult", "load_ct_mesh", "run"]
