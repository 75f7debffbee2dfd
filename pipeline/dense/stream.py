"""Depth maps and fused points streamed through the run folder, so that the dense stage's memory
does not grow with the number of keyframes.

- :class:`DepthStore` writes each depth map to ``dense/depth_maps/<view>.photometric.bin``
  (COLMAP's array format and naming: after the NCC and texture filters) as soon as it is
  computed and reads maps back on demand, keeping only the most recently used ``VIEW_CACHE`` in
  memory (fusion visits a view and its neighbours, which for a video are close in time); the
  fusion writes each map reduced to its pixels that passed the consistency check as
  ``<view>.geometric.bin``.
- :class:`VoxelAccumulator` merges the fused points of each view into a voxel grid as they come
  (mean position, colour and normal; most agreeing views and widest triangulation angle per
  voxel), so the cloud held is bounded by the surface seen, not by views x pixels.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from pipeline.dense.colmap_io import read_colmap_array, write_colmap_array
from pipeline.dense.views import VIEW_CACHE


class DepthStore:
    """A sequence of (H, W) depth tensors kept on disk; ``store[i]`` reads view ``i``'s map."""

    def __init__(self, folder: Path, names: list[str], shape: tuple[int, int], device, cache: int = VIEW_CACHE):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.names = list(names)
        self.shape = tuple(shape)
        self.device = device
        self._cache: OrderedDict[int, torch.Tensor] = OrderedDict()
        self._size = cache

    def __len__(self) -> int:
        return len(self.names)

    def path(self, i: int, kind: str = "photometric") -> Path:
        return self.folder / f"{self.names[i]}.{kind}.bin"

    def put_accepted(self, i: int, depth: torch.Tensor) -> None:
        """Write view ``i``'s depth map reduced to its consistent pixels (``.geometric.bin``)."""
        write_colmap_array(self.path(i, "geometric"), depth.detach().cpu().numpy().astype(np.float32))

    def put(self, i: int, depth: torch.Tensor) -> None:
        write_colmap_array(self.path(i), depth.detach().cpu().numpy().astype(np.float32))
        self._cache.pop(i, None)

    def clear(self) -> None:
        """Forget the maps held in memory (after the files were replaced)."""
        self._cache.clear()

    def __getitem__(self, i: int) -> torch.Tensor:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        p = self.path(i)
        d = torch.from_numpy(read_colmap_array(p)) if p.is_file() else torch.zeros(self.shape)
        d = d.to(self.device)
        self._cache[i] = d
        while len(self._cache) > self._size:
            self._cache.popitem(last=False)
        return d


class VoxelAccumulator:
    """Points merged per voxel of side ``voxel`` (world units) as they are added.

    Raw points are buffered and merged into the grid whenever the buffer exceeds ``buffer``
    points, which keeps the cost of a merge (a sort) amortised.
    """

    def __init__(self, voxel: float, buffer: int = 500_000):
        if not voxel > 0:
            raise ValueError("voxel must be > 0")
        self.voxel = float(voxel)
        self.buffer = int(buffer)
        self._parts: list[tuple] = []
        self._n_buffered = 0
        self._grid: tuple | None = None  # (keys (M,3) int64, count, sum xyz, sum rgb, sum n, max views, max angle)
        self.num_added = 0

    def add(self, xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray, num_views: np.ndarray,
            angle_deg: np.ndarray) -> None:
        if len(xyz) == 0:
            return
        self._parts.append((np.asarray(xyz, np.float64), np.asarray(rgb, np.float64), np.asarray(normals, np.float64),
                            np.asarray(num_views, np.int32), np.asarray(angle_deg, np.float64)))
        self._n_buffered += len(xyz)
        self.num_added += len(xyz)
        if self._n_buffered >= self.buffer:
            self._merge()

    def _merge(self) -> None:
        if not self._parts:
            return
        xyz = np.concatenate([p[0] for p in self._parts])
        keys = np.floor(xyz / self.voxel).astype(np.int64)
        cnt = np.ones(len(xyz))
        cols = [cnt, xyz, np.concatenate([p[1] for p in self._parts]), np.concatenate([p[2] for p in self._parts])]
        views = np.concatenate([p[3] for p in self._parts])
        ang = np.concatenate([p[4] for p in self._parts])
        self._parts, self._n_buffered = [], 0
        if self._grid is not None:
            gk, gc, gx, gr, gn, gv, ga = self._grid
            keys = np.concatenate([gk, keys])
            cols = [np.concatenate([gc, cols[0]]), np.concatenate([gx, cols[1]]), np.concatenate([gr, cols[2]]),
                    np.concatenate([gn, cols[3]])]
            views = np.concatenate([gv, views])
            ang = np.concatenate([ga, ang])
        uk, inv = np.unique(keys, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        m = len(uk)
        c = np.bincount(inv, weights=cols[0], minlength=m)

        def sum3(a):
            return np.stack([np.bincount(inv, weights=a[:, k], minlength=m) for k in range(3)], 1)

        v = np.zeros(m, np.int32)
        np.maximum.at(v, inv, views)
        a = np.full(m, -np.inf)
        np.maximum.at(a, inv, np.nan_to_num(ang, nan=-np.inf))
        self._grid = (uk, c, sum3(cols[1]), sum3(cols[2]), sum3(cols[3]), v, a)

    def result(self):
        """(xyz mean, rgb uint8 mean, normal mean (not normalised), max views, max angle (NaN if unknown))."""
        self._merge()
        if self._grid is None:
            z = np.zeros((0, 3))
            return z, z.astype(np.uint8), z, np.zeros(0, np.int32), np.zeros(0)
        _, c, sx, sr, sn, v, a = self._grid
        c = c[:, None]
        return (sx / c, np.clip(np.round(sr / c), 0, 255).astype(np.uint8), sn / c, v,
                np.where(np.isfinite(a), a, np.nan))
