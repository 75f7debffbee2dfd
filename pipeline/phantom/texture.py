"""Procedural mucosa texture: albedo as a smooth 3-D function of the surface point (mm).

Because the albedo depends only on the 3-D point, the same tissue looks the same in every frame,
which is what structure-from-motion needs. Layers (all band-limited periodic value noise, tiled
with a different rotation per layer so that the tiling does not show):

* blotches (``blotch_scale_mm``): large pale/red patches;
* detail (``detail_scale_mm``) and speckle (``speckle_scale_mm``): fine multi-scale contrast;
* vessels: thin dark-red lines along the zero set of a smooth noise (``vessel_scale_mm``).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.spatial.transform import Rotation

from pipeline.phantom.config import TextureConfig

_N = 48          # lattice cells per period of the noise tile
_CELLS = 4.0     # lattice cells per feature size


class MucosaTexture:
    """Albedo(p) for surface points p (N,3) in mm; deterministic for ``seed``.

    Example:
        >>> tex = MucosaTexture(TextureConfig(), seed=0)
        >>> tex.albedo(np.zeros((2, 3))).shape
        (2, 3)
    """

    def __init__(self, cfg: TextureConfig, seed: int):
        self.cfg = cfg
        rng = np.random.default_rng(np.random.SeedSequence([seed, 777]))
        self.tiles = []
        for _ in range(5):
            t = gaussian_filter(rng.standard_normal((_N, _N, _N)), sigma=1.6, mode="wrap")
            t = (t - t.mean()) / t.std()
            self.tiles.append(t.astype(np.float32))
        self.rots = Rotation.random(6, random_state=rng).as_matrix()
        self.offsets = rng.uniform(0, _N, size=(6, 3))

    def _noise(self, p: np.ndarray, layer: int, scale_mm: float) -> np.ndarray:
        q = (p @ self.rots[layer].T) * (_CELLS / scale_mm) + self.offsets[layer]
        tile = self.tiles[layer % len(self.tiles)]
        return map_coordinates(tile, q.T, order=1, mode="grid-wrap", prefilter=False)

    def albedo(self, points_mm: np.ndarray) -> np.ndarray:
        """(N,3) linear RGB albedo in [0, 1] at ``points_mm`` (N,3)."""
        c = self.cfg
        p = np.asarray(points_mm, np.float64)
        base = np.asarray(c.base_rgb, np.float64)
        blotch = self._noise(p, 0, c.blotch_scale_mm)
        detail = self._noise(p, 1, c.detail_scale_mm) + 0.5 * self._noise(p, 2, c.detail_scale_mm * 0.5)
        speckle = self._noise(p, 3, c.speckle_scale_mm)
        vess = self._noise(p, 4, c.vessel_scale_mm)
        vess2 = self._noise(p, 5, c.vessel_scale_mm * 0.45)
        lum = np.exp(c.blotch_strength * np.tanh(blotch) + c.detail_strength * 0.6 * detail
                     + c.speckle_strength * speckle)
        rgb = base[None, :] * lum[:, None]
        # blotches also shift the hue: redder where blotch > 0, paler (more yellow-white) where < 0
        hue = np.tanh(blotch)[:, None] * c.blotch_strength
        rgb = rgb * np.exp(hue * np.array([0.15, -0.35, -0.35])[None, :])
        v = np.exp(-(vess / c.vessel_width) ** 2) + 0.6 * np.exp(-(vess2 / (c.vessel_width * 0.8)) ** 2)
        v = np.clip(v, 0, 1)[:, None] * c.vessel_strength
        vessel_rgb = np.array([0.35, 0.03, 0.04])
        rgb = rgb * (1 - v) + vessel_rgb[None, :] * v
        return np.clip(rgb, 0.0, 1.0)
