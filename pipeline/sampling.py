"""Random subsets shared by the stages (the report's display subsample, the registration's ICP subsamples)."""

from __future__ import annotations

import numpy as np


def subsample_indices(n: int, k: int, rng: int | np.random.Generator) -> np.ndarray:
    """Sorted indices of ``k`` of ``n`` items drawn uniformly without replacement; all ``n`` when
    ``k <= 0`` (no limit) or ``k >= n``.

    ``rng``: a seed, or a generator whose stream the draw advances (``np.random.default_rng``
    returns a generator unchanged). Sorted so that the subset keeps the items' order.

    >>> subsample_indices(5, 3, 0).tolist(), subsample_indices(5, 0, 0).tolist()
    ([2, 3, 4], [0, 1, 2, 3, 4])
    """
    if k <= 0 or k >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(rng).choice(n, size=k, replace=False))
