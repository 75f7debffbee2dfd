"""Free space of the CT lumen: ray casting against the CT mesh, interior camera positions and
per-position depth tables (a ray-distance field that scores very many hypotheses per second).

The endoscope's cameras sit in the air of the lumen and each reconstructed point is the first
wall a camera's ray meets. So at the true pose every camera is inside the lumen, and the ray
from a camera towards one of its points is free until the point. This module answers those
questions for the CT mesh with Open3D's ray casting (Embree, float32: coordinates are taken
relative to the mesh centre so float32 keeps ~1e-4 mm).

Which side of a wall is air is decided once per connected component of the mesh, from its
winding and two ray votes (a ray along the normal into the lumen meets another wall; a ray from
far outside first meets a wall from its tissue side), so the caller's normal convention does
not matter. A point is in the lumen when most walls it sees face it with their air side. That
holds for open, incomplete surfaces (a nasal cavity with a missing patch), where counting walls
in every direction does not: rays from a camera in the air escape through the gap, and a
camera in the tissue between patches is walled in.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

# directions probing whether a point is enclosed by walls (the 14 of a cube's faces and corners)
_PROBE = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
                  + [[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=np.float64)
_PROBE /= np.linalg.norm(_PROBE, axis=1, keepdims=True)


def cube_directions(n: int) -> np.ndarray:
    """Unit directions (6 n^2, 3) of the cells of a cube map (index order of :func:`cube_index`)."""
    c = (np.arange(n) + 0.5) / n * 2 - 1
    u, v = np.meshgrid(c, c, indexing="ij")
    out = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            d = np.zeros((n * n, 3))
            d[:, axis] = sign
            d[:, (axis + 1) % 3] = u.ravel()
            d[:, (axis + 2) % 3] = v.ravel()
            out.append(d)
    D = np.vstack(out)
    return D / np.linalg.norm(D, axis=1, keepdims=True)


def cube_index(dirs: np.ndarray, n: int) -> np.ndarray:
    """Cube-map cell of each direction (..., 3) -> (...) int."""
    d = np.asarray(dirs)
    a = np.abs(d)
    axis = np.argmax(a, axis=-1)
    top = np.take_along_axis(a, axis[..., None], -1)[..., 0]
    sign = np.take_along_axis(d, axis[..., None], -1)[..., 0] < 0
    u = np.take_along_axis(d, ((axis + 1) % 3)[..., None], -1)[..., 0] / top
    v = np.take_along_axis(d, ((axis + 2) % 3)[..., None], -1)[..., 0] / top
    iu = np.clip(((u + 1) * 0.5 * n).astype(np.int64), 0, n - 1)
    iv = np.clip(((v + 1) * 0.5 * n).astype(np.int64), 0, n - 1)
    return ((axis * 2 + sign) * n + iu) * n + iv


@dataclass
class LumenTable:
    """Interior positions of the lumen and the depth to the wall from each along a cube map."""

    positions: np.ndarray
    """(J,3) grid points in the air of the lumen (CT mm)."""
    wall_distance_mm: np.ndarray
    """(J,) distance of each position to the nearest wall."""
    depth_mm: np.ndarray
    """(J, 6 n^2) float32 distance to the first wall along each cube-map direction (1e4 = none)."""
    n: int
    """Cube-map cells per face side."""
    spacing_mm: float
    """Grid spacing of the positions."""

    @functools.cached_property
    def log_depth(self) -> np.ndarray:
        """(J, 6 n^2) float32 log of ``depth_mm``, C-contiguous (what the search's scoring reads)."""
        return np.ascontiguousarray(np.log(self.depth_mm), np.float32)


class FreeSpace:
    """Ray casting against one CT mesh."""

    def __init__(self, vertices_mm: np.ndarray, faces: np.ndarray):
        from pipeline._o3d import o3d

        V = np.asarray(vertices_mm, np.float64)
        self.origin = V.mean(axis=0)
        self.lo, self.hi = V.min(axis=0), V.max(axis=0)
        self.diagonal_mm = float(np.linalg.norm(self.hi - self.lo))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor((V - self.origin).astype(np.float32)),
                                  o3d.core.Tensor(np.asarray(faces).astype(np.uint32)))
        self._o3d = o3d
        self._table: LumenTable | None = None
        self._table_key: tuple = ()
        self._air_normals = self._orient(V - self.origin, np.asarray(faces, np.int64))
        self.oriented = bool(np.any(self._air_normals))
        """Whether the air side of at least one component could be decided (else the lumen test
        falls back to counting the walls around a point)."""

    def _orient(self, V0: np.ndarray, F: np.ndarray, rays: int = 200, min_vote: float = 0.2) -> np.ndarray:
        """(F,3) unit face normals turned to point into the air, zero on components whose votes
        (each in [-1, 1], summed) stay under ``min_vote``: their side is left undecided."""
        import trimesh

        from pipeline.ct.clean import lumen_votes

        tri = V0[F]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        if len(F) == 0:
            return n
        labels = trimesh.graph.connected_component_labels(trimesh.Trimesh(V0, F, process=False).face_adjacency,
                                                          node_count=len(F))
        n_comp = int(labels.max()) + 1
        rng = np.random.default_rng(0)
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(n_comp + 1))
        picks, dirs = [], []
        for a, b in zip(bounds[:-1], bounds[1:]):  # per component: its faces, then its outside rays
            ids = order[a:b]
            picks.append(ids if len(ids) <= rays else rng.choice(ids, rays, replace=False))
            dirs.append(rng.normal(size=(len(picks[-1]), 3)))
        sel = np.concatenate(picks)
        owner = labels[sel]
        centre = tri[sel].mean(axis=1)
        # along the normal: into the lumen a ray meets the opposite wall, into tissue it mostly
        # escapes (the CT stage's orientation vote)
        along_normal = lumen_votes(V0, F, sel, cast=lambda o, d: self.cast(o + self.origin, d))
        count = np.maximum(np.bincount(owner, minlength=n_comp), 1)
        vote = np.bincount(owner, along_normal.astype(np.float64), n_comp) / count
        # from far outside (tissue) a ray enters the air: its first wall faces it with the tissue
        # side, so an air normal points along the ray
        u = np.concatenate(dirs)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        t, pid = self._first_hits(centre + u * self.diagonal_mm, -u)
        hit = np.isfinite(t)
        pid = np.where(hit, pid, 0)
        own = hit & (labels[pid] == owner)
        along = np.sign(np.einsum("ij,ij->i", n[pid], -u))
        n_own = np.bincount(owner[own], minlength=n_comp)
        vote += np.bincount(owner[own], along[own], n_comp) / np.maximum(n_own, 1)
        sign = np.where(np.abs(vote) >= min_vote, np.sign(vote), 0.0)
        return n * sign[labels][:, None]

    def _first_hits(self, origins_local: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, face id) of the first wall along each ray (origins relative to the mesh centre)."""
        rays = np.hstack([origins_local, dirs]).astype(np.float32)
        out = self._scene.cast_rays(self._o3d.core.Tensor(rays))
        return out["t_hit"].numpy().astype(np.float64), out["primitive_ids"].numpy().astype(np.int64)

    def air_votes(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(air, tissue): how many of the 14 probe rays from each point (N,3) first meet a wall
        on its air side (the point is in the air there) or on its tissue side; rays that escape
        or meet an undecided component count for neither."""
        P = np.asarray(points, np.float64).reshape(-1, 3)
        d = np.tile(_PROBE, (len(P), 1))
        t, pid = self._first_hits(np.repeat(P - self.origin, len(_PROBE), 0), d)
        hit = np.isfinite(t)
        pid = np.where(hit, pid, 0)
        facing = np.einsum("ij,ij->i", self._air_normals[pid], d)
        air = (hit & (facing < 0)).reshape(len(P), -1).sum(axis=1)
        tissue = (hit & (facing > 0)).reshape(len(P), -1).sum(axis=1)
        return air, tissue

    def in_lumen(self, points: np.ndarray, *, min_air_fraction: float = 0.5, min_air_rays: int = 2) -> np.ndarray:
        """(N,) True where a point is in the air of the lumen: at least ``min_air_rays`` of its
        probe rays and ``min_air_fraction`` of those that meet a decided wall see an air side.
        On a mesh with no decided side: enclosed by walls in ``min_air_fraction`` of the directions."""
        if not self.oriented:
            return self.enclosure(points) >= min_air_fraction
        air, tissue = self.air_votes(points)
        return (air >= min_air_rays) & (air >= min_air_fraction * (air + tissue))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Distance (mm) to the first wall along each unit ray from ``origins`` (inf = none)."""
        o = np.broadcast_to(np.asarray(origins, np.float64), np.shape(dirs)).reshape(-1, 3)
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        if len(d) == 0:
            return np.zeros(0)
        rays = np.hstack([o - self.origin, d]).astype(np.float32)
        t = self._scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        return t.reshape(np.shape(dirs)[:-1])

    def enclosure(self, points: np.ndarray) -> np.ndarray:
        """Fraction (N,) of 14 probe directions in which a ray from each point meets a wall."""
        P = np.asarray(points, np.float64).reshape(-1, 3)
        t = self.cast(np.repeat(P, len(_PROBE), 0), np.tile(_PROBE, (len(P), 1))).reshape(len(P), len(_PROBE))
        return np.mean(np.isfinite(t), axis=1)

    def blocked(self, origins: np.ndarray, targets: np.ndarray, tol_mm: float) -> np.ndarray:
        """(N,) True where a wall lies on the segment origin -> target more than ``tol_mm``
        before the target (origins (N,3) or (3,))."""
        o = np.broadcast_to(np.asarray(origins, np.float64), np.shape(targets))
        v = np.asarray(targets, np.float64) - o
        L = np.linalg.norm(v, axis=-1)
        d = v / np.maximum(L, 1e-300)[..., None]
        t = self.cast(o, d)
        return t < L - tol_mm

    def lumen_table(self, tree, *, n: int = 12, max_positions: int = 1500, min_wall_mm: float = 0.5,
                    min_enclosure: float = 0.6) -> LumenTable:
        """Interior grid positions (in the lumen, :meth:`in_lumen` with ``min_enclosure`` of the
        decided walls facing them with their air side; >= ``min_wall_mm`` from every wall), at
        most ``max_positions`` (the grid spacing grows until they fit), with their cube-map
        depths. Cached per (n, max_positions, min_wall_mm, min_enclosure): built once per mesh."""
        settings = (n, max_positions, min_wall_mm, min_enclosure)
        if self._table is not None and self._table_key == settings:
            return self._table
        ext = self.hi - self.lo
        vol = float(np.prod(np.maximum(ext, 1e-9)))
        g = max(vol / 150_000.0, 1e-9) ** (1 / 3)
        axes = [np.arange(self.lo[k] + g / 2, self.hi[k], g) for k in range(3)]
        G = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        d = np.asarray(tree.closest_points(G).distances)
        keep = d >= max(min_wall_mm, 0.25 * g)
        G, d = G[keep], d[keep]
        inside = self.in_lumen(G, min_air_fraction=min_enclosure) if len(G) else np.zeros(0, bool)
        G, d = G[inside], d[inside]
        spacing = g
        # coarsen to at most max_positions: keep one per cell of a growing grid (the one
        # farthest from the walls: cameras travel near the middle of the lumen more often)
        while len(G) > max_positions:
            spacing *= 1.25
            cell = np.floor((G - self.lo) / spacing).astype(np.int64)
            key = (cell[:, 0] * 1_000_003 + cell[:, 1]) * 1_000_003 + cell[:, 2]
            order = np.lexsort((-d, key))
            first = np.r_[True, key[order][1:] != key[order][:-1]]
            sel = order[first]
            G, d = G[sel], d[sel]
        dirs = cube_directions(n)
        depth = self.cast(np.repeat(G, len(dirs), 0), np.tile(dirs, (len(G), 1))).reshape(len(G), len(dirs))
        depth = np.where(np.isfinite(depth), depth, 1e4).astype(np.float32)
        self._table = LumenTable(G, d, depth, n, float(spacing))
        self._table_key = settings
        return self._table
