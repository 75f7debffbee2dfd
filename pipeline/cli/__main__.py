"""``python -m pipeline.cli`` runs the ``endorecon`` command (as ``python -m pipeline`` does)."""

from pipeline.cli import entrypoint

entrypoint()
