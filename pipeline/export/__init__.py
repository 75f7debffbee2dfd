"""Exports of a run for other tools: 3D Slicer (:func:`pipeline.export.slicer.export_slicer`)."""
