"""Many cases at once: ``endorecon batch cohort.yaml`` on Dask distributed, with a cohort report.

- :mod:`pipeline.batch.manifest`: the cohort manifest (defaults + cases, paths relative to it).
- :mod:`pipeline.batch.engine`: one Dask task per (case, stage), chained per case, run through the
  same orchestrator and fingerprints as ``endorecon run`` (a rerun redoes only what changed).
- :mod:`pipeline.batch.report`: ``cohort.html`` + ``cohort.csv`` + ``cohort.json``.
- :mod:`pipeline.batch.phantoms`: a cohort of varied phantom cases (``endorecon phantom-cohort``).
"""

from pipeline.batch.manifest import Case, Cohort, load_manifest

__all__ = ["Case", "Cohort", "load_manifest"]
