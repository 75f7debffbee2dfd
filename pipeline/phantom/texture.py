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
        # layers 6 (vessel mask) and 7 (micro-relief), drawn after the others so that the original
        # six layers of a seed stay bit-identical
        self.rots = np.concatenate([self.rots, Rotation.random(2, random_state=rng).as_matrix()])
        self.offsets = np.concatenate([self.offsets, rng.uniform(0, _N, size=(2, 3))])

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
        zero = np.zeros(len(p))
        # a layer of zero strength is not looked up (each lookup is ~20 % of a frame's texture time)
        detail = (self._noise(p, 1, c.detail_scale_mm) + 0.5 * self._noise(p, 2, c.detail_scale_mm * 0.5)
                  if c.detail_strength != 0 else zero)
        speckle = self._noise(p, 3, c.speckle_scale_mm) if c.speckle_strength != 0 else zero
        vess = self._noise(p, 4, c.vessel_scale_mm)
        vess2 = self._noise(p, 5, c.vessel_scale_mm * 0.45)
        lum = np.exp(c.blotch_strength * np.tanh(blotch) + c.detail_strength * 0.6 * detail
                     + c.speckle_strength * speckle)
        rgb = base[None, :] * lum[:, None]
        # blotches also shift the hue: redder where blotch > 0, paler (more yellow-white) where < 0
        hue = np.tanh(blotch)[:, None] * c.blotch_strength
        rgb = rgb * np.exp(hue * np.array([0.15, -0.35, -0.35])[None, :])
        v = np.exp(-(vess / c.vessel_width) ** 2) + 0.6 * np.exp(-(vess2 / (c.vessel_width * 0.8)) ** 2)
        v = np.clip(v, 0, 1) * c.vessel_strength
        if c.vessel_sparsity > 0:
            # vessels only where a large-scale noise exceeds its (1 - sparsity) quantile (~normal noise)
            from scipy.special import ndtri

            m = self._noise(p, 6, 3.0 * c.vessel_scale_mm)
            v = v * np.clip((m - ndtri(c.vessel_sparsity)) / 0.5, 0.0, 1.0)
        v = v[:, None]
        vessel_rgb = np.array([0.35, 0.03, 0.04])
        rgb = rgb * (1 - v) + vessel_rgb[None, :] * v
        return np.clip(rgb, 0.0, 1.0)

    def bump_normals(self, points_mm: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Unit normals (N,3) perturbed by the gradient of the micro-relief at ``points_mm`` (N,3).

        The relief is ``bump_scale_mm`` x noise; its tangential gradient tilts the normal by about
        ``bump_strength`` (radians, for unit noise slope). Unchanged when ``bump_strength`` is 0.
        """
        c = self.cfg
        if c.bump_strength <= 0:
            return normals
        p = np.asarray(points_mm, np.float64)
        eps = 0.15 * c.bump_scale_mm
        f0 = self._noise(p, 7, c.bump_scale_mm)
        g = np.stack([(self._noise(p + eps * e, 7, c.bump_scale_mm) - f0) / eps for e in np.eye(3)], 1)
        g *= c.bump_scale_mm / _CELLS  # slope of a unit-variance noise per feature cell
        g -= normals * np.einsum("ij,ij->i", g, normals)[:, None]
        n = normals - c.bump_strength * g
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
