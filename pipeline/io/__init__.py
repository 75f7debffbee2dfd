"""File formats shared by several stages (no stage logic here).

* :mod:`pipeline.io.ply`: the one PLY reader/writer (every vertex property kept).
* :mod:`pipeline.io.mesh`: the one surface-mesh reader (STL, PLY, OBJ, OFF, VTK, VTP) and the CT unit checks.
* :mod:`pipeline.io.vtk_xml`: decoding of VTK XML ``DataArray`` elements (VTP files).
* :mod:`pipeline.io.video`: the video / image-folder frame reader of the frames and nav stages.
"""
