"""``python -m pipeline`` runs the ``endorecon`` command."""

from pipeline.cli import entrypoint

entrypoint()
