"""Alias of :mod:`pipeline.io.ply`, the package's one PLY reader/writer (moved there so the ct,
dense, export and phantom code need not import the report stage)."""

from pipeline.io.ply import PlyData, read_ply, write_ply

__all__ = ["PlyData", "read_ply", "write_ply"]
