"""Mesh clean-up and orientation of the CT surface.

Merge duplicate vertices, drop degenerate and duplicate faces and unreferenced vertices, make
the winding consistent per connected component, then orient every component so that its
normals point INTO the lumen (the air side): a ray cast along a face normal into the lumen
meets the opposite wall, one cast outward mostly escapes (works for closed and open tubes).
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import InputError
from pipeline.log import get_logger
from pipeline.mesh_utils import merge_coincident_vertices

log = get_logger(__name__)


def lumen_votes(vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, cast=None) -> np.ndarray:
    """For the given faces: +1 when a ray along the face normal hits the mesh again, else -1.
    ``cast(origins, dirs) -> distances`` (inf = none) casts against a scene the caller already
    has; by default one is built for the mesh."""
    if cast is None:
        from pipeline._o3d import o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))

        def cast(o, d):
            return scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))["t_hit"].numpy()

    tri = vertices[faces[face_ids]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    extent = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    origin = tri.mean(axis=1) + n * 1e-4 * extent
    return np.where(np.isfinite(cast(origin, n)), 1, -1)


def _merge_and_drop_degenerate(V: np.ndarray, F: np.ndarray, extent: float, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Merge coinciding vertices, drop degenerate and duplicate faces, then unreferenced vertices."""
    V, F = merge_coincident_vertices(V, F, extent * 1e-9)  # to ~1e-9 of the extent
    # degenerate (repeated corner or zero area) and duplicate faces
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    tri = V[F]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    ok &= area2 > (extent * 1e-9) ** 2
    F = F[ok]
    if len(F):
        _, uniq = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
        F = F[np.sort(uniq)]
    if len(F) == 0:
        raise InputError(f"{name}: no non-degenerate triangles left after cleaning; re-export the surface")
    used = np.unique(F)
    remap = np.full(len(V), -1, np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]


def _check_manifold(F: np.ndarray, max_nonmanifold_fraction: float, name: str) -> int:
    """Number of edges shared by more than two faces; :class:`InputError` above the allowed fraction."""
    edges = np.sort(np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    n_nonmanifold = int((counts > 2).sum())
    if n_nonmanifold > max_nonmanifold_fraction * len(counts):
        raise InputError(
            f"{name}: {n_nonmanifold} of {len(counts)} edges are shared by more than two faces "
            "(non-manifold beyond repair); remesh the surface (e.g. MeshLab) and retry"
        )
    return n_nonmanifold


def _orient_components(V: np.ndarray, F: np.ndarray, labels: np.ndarray, *, orient_rays: int, orient: bool,
                       seed: int) -> tuple[int, int]:
    """Flip, in place in ``F``, each connected component whose ray votes say it faces the tissue
    (up to ``orient_rays`` faces per component cast against the whole mesh); returns
    ``(components, flipped components)``. With ``orient=False`` nothing is cast or flipped."""
    rng = np.random.default_rng(seed)
    flipped = 0
    n_comp = int(labels.max()) + 1 if len(labels) else 0
    picks, owner = [], []
    for c in range(n_comp):
        ids = np.flatnonzero(labels == c)
        sel = ids if len(ids) <= orient_rays else rng.choice(ids, orient_rays, replace=False)
        picks.append(sel)
        owner.append(np.full(len(sel), c))
    votes = lumen_votes(V, F, np.concatenate(picks)) if orient else np.ones(sum(map(len, picks)))
    owner = np.concatenate(owner)
    for c in range(n_comp):
        if votes[owner == c].sum() < 0:
            F[labels == c] = F[labels == c][:, ::-1]
            flipped += 1
    return n_comp, flipped


def clean_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    max_nonmanifold_fraction: float = 0.05,
    orient_rays: int = 400,
    name: str = "mesh",
    orient: bool = True,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Clean a triangle mesh and orient its faces towards the lumen.

    With ``orient=False`` the winding is only made consistent; ``info["labels"]`` holds the
    (F,) component label of every face for a later orientation.

    Returns:
        ``(vertices (V,3), faces (F,3), info)`` with info counts: ``merged_vertices``,
        ``dropped_faces``, ``components``, ``flipped_components``, ``nonmanifold_edges``,
        ``watertight``.

    Raises:
        InputError: nothing left after cleaning, or too many non-manifold edges.
    """
    import trimesh

    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    n_v0, n_f0 = len(V), len(F)
    extent = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) if len(V) else 0.0
    if extent <= 0:
        raise InputError(f"{name}: all vertices coincide; the mesh is empty or degenerate")
    V, F = _merge_and_drop_degenerate(V, F, extent, name)
    n_nonmanifold = _check_manifold(F, max_nonmanifold_fraction, name)
    mesh = trimesh.Trimesh(V, F, process=False)
    trimesh.repair.fix_winding(mesh)
    F = np.asarray(mesh.faces, dtype=np.int64)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(F))
    n_comp, flipped = _orient_components(V, F, labels, orient_rays=orient_rays, orient=orient, seed=seed)
    info = {
        "merged_vertices": int(n_v0 - len(V)),
        "dropped_faces": int(n_f0 - len(F)),
        "components": n_comp,
        "flipped_components": flipped,
        "nonmanifold_edges": n_nonmanifold,
        "watertight": bool(mesh.is_watertight),
        "labels": labels,
    }
    log.debug("%s cleaned: %s", name, info)
    return V, F, info
