"""Synthetic registration problems with ground truth (benchmark and tests).

* :func:`bent_bifurcating_airway`: a bent, tapering tube that splits into two asymmetric
  branches, meshed to a requested triangle count (an anatomy independent of
  ``pipeline.phantom.anatomy.make_airway``, which the benchmark uses by default).
* :func:`centreline_of_tube`: an approximate centreline of a tube-like mesh (the real airway).
* :func:`camera_visible_cloud`: what a forward-looking camera moving along a centreline sees:
  ray hits from poses along a connected stretch, grown until the seen wall area reaches a
  fraction of the whole, sampled by area, with Gaussian noise and uniform outliers.
* :func:`random_similarity`: a random similarity (log-uniform scale, uniform rotation,
  translation in a ball).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.register import solvers as sv


@dataclass
class Tube:
    """A tube-like triangle mesh and the centreline the camera travels along."""

    vertices: np.ndarray
    """(V,3) mm."""
    faces: np.ndarray
    """(F,3)."""
    path: np.ndarray
    """(K,3) camera path (mm), ordered."""


def _curve(p0, d0, length, curvature_fn, torsion_axis, step=0.1):
    """Integrate a planar-ish curve with curvature kappa(s) bending about a rotating axis."""
    pts = [np.asarray(p0, float)]
    d = np.asarray(d0, float) / np.linalg.norm(d0)
    n = np.cross(d, torsion_axis)
    n /= np.linalg.norm(n)
    s = 0.0
    while s < length:
        k = curvature_fn(s)
        d = d + step * k * n
        d /= np.linalg.norm(d)
        n = n - np.dot(n, d) * d
        n /= np.linalg.norm(n)
        pts.append(pts[-1] + step * d)
        s += step
    return np.array(pts)


def bent_bifurcating_airway(n_triangles: int = 300_000, seed: int = 0) -> Tube:
    """A bent, tapering trachea (~100 mm, radius 8 -> 7 mm) splitting into two bronchi.

    The curvature varies along the trachea and the two branches differ in radius, angle and
    bend, so that no sliding or rolling along the tube maps the surface onto itself.
    """
    import trimesh
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(seed)
    tr = _curve([0, 0, 0], [0, 0, -1], 100.0, lambda s: 0.004 + 0.006 * np.sin(s / 18.0), np.array([0.0, 1.0, 0.3]))
    end, d_end = tr[-1], (tr[-1] - tr[-20]) / np.linalg.norm(tr[-1] - tr[-20])
    side = np.cross(d_end, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)

    def branch(angle_deg, length, kappa, sign):
        a = np.radians(angle_deg)
        d0 = np.cos(a) * d_end + sign * np.sin(a) * side
        return _curve(end, d0, length, lambda s: kappa, np.array([0.2, 1.0, 0.0]))

    b1 = branch(30 + rng.uniform(-2, 2), 50.0, 0.012, 1)
    b2 = branch(48 + rng.uniform(-2, 2), 40.0, -0.02, -1)
    r_tr = np.linspace(8.0, 7.0, len(tr))
    r_b1 = np.linspace(6.0, 5.0, len(b1))
    r_b2 = np.linspace(5.0, 4.0, len(b2))
    cl = np.vstack([tr, b1, b2])
    rad = np.concatenate([r_tr, r_b1, r_b2])
    kd = cKDTree(cl)

    # coarse implicit surface, marching cubes, then subdivide and project onto the surface
    h = float(np.clip(0.9 * np.sqrt(28600 * 4 / n_triangles), 0.3, 1.6))  # ~n/4 triangles, subdivided once
    lo = cl.min(axis=0) - 10
    hi = cl.max(axis=0) + 10
    axes = [np.arange(lo[i], hi[i], h) for i in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist, j = kd.query(G, distance_upper_bound=12.0)
    field = np.full(len(G), 5.0)
    ok = np.isfinite(dist)
    field[ok] = np.minimum(dist[ok] - rad[j[ok]], 5.0)
    field = field.reshape([len(a) for a in axes])
    verts, faces, _, _ = marching_cubes(field, 0.0, spacing=(h, h, h))
    verts = verts + lo
    mesh = trimesh.Trimesh(verts, faces, process=True)
    mesh = mesh.subdivide()
    V = np.asarray(mesh.vertices, dtype=np.float64)
    for _ in range(2):
        _, j = kd.query(V)
        off = V - cl[j]
        V = cl[j] + off / np.linalg.norm(off, axis=1, keepdims=True) * rad[j][:, None]
    mesh = trimesh.Trimesh(V, mesh.faces, process=False)
    if len(mesh.faces) > n_triangles * 1.05:
        from pipeline._o3d import o3d

        om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(mesh.faces))
        om = om.simplify_quadric_decimation(int(n_triangles))
        V, F = np.asarray(om.vertices), np.asarray(om.triangles)
    else:
        F = np.asarray(mesh.faces)
    return Tube(np.ascontiguousarray(V), np.ascontiguousarray(F, dtype=np.int64), np.vstack([tr, b1[1:]]))


def centreline_of_tube(vertices: np.ndarray, bin_mm: float = 3.0, smooth: int = 3) -> np.ndarray:
    """Approximate centreline: centroids of slabs across the main principal axis, smoothed."""
    V = np.asarray(vertices, dtype=np.float64)
    c = V.mean(axis=0)
    w, E = np.linalg.eigh(np.cov((V - c).T))
    axis = E[:, np.argmax(w)]
    t = (V - c) @ axis
    edges = np.arange(t.min(), t.max() + bin_mm, bin_mm)
    cents = []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (t >= a) & (t < b)
        if sel.sum() >= 10:
            cents.append(V[sel].mean(axis=0))
    P = np.array(cents)
    for _ in range(smooth):
        P[1:-1] = (P[:-2] + 2 * P[1:-1] + P[2:]) / 4
    return P


def _resample(path: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    si = np.arange(0, s[-1], step)
    return np.column_stack([np.interp(si, s, path[:, k]) for k in range(3)])


def camera_visible_cloud(
    tube: Tube,
    *,
    area_fraction: float,
    n_points: int,
    noise_mm: float,
    outlier_fraction: float,
    rng: np.random.Generator,
    fov_deg: float = 110.0,
    rays: int = 48,
    step_mm: float = 2.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points a camera sees moving along a stretch of ``tube.path`` (CT mm).

    The stretch starts at a random pose and grows forward (then backward at the path's end)
    until the seen faces cover ``area_fraction`` of the wall area.

    Returns:
        ``(cloud (n_points,3), truth (n_in,3), is_inlier (n_points,) bool)``: the noisy cloud
        with outliers (mixed), the noise-free surface points of its inliers in the same order
        as ``cloud[is_inlier]``.
    """
    from pipeline._o3d import o3d

    V, F = tube.vertices, tube.faces
    tri = V[F]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = areas.sum()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    path = _resample(tube.path, step_mm)
    half = np.tan(np.radians(fov_deg) / 2)
    u = np.linspace(-half, half, rays)
    gu, gv = np.meshgrid(u, u)
    keep = gu**2 + gv**2 <= half**2
    dirs_cam = np.column_stack([gu[keep], gv[keep], np.ones(keep.sum())])
    dirs_cam /= np.linalg.norm(dirs_cam, axis=1, keepdims=True)

    def seen_faces(k: int) -> np.ndarray:
        fwd = path[min(k + 1, len(path) - 1)] - path[max(k - 1, 0)]
        fwd /= np.linalg.norm(fwd)
        a = np.cross(fwd, [0.3, 0.5, 0.8])
        a /= np.linalg.norm(a)
        b = np.cross(fwd, a)
        R = np.column_stack([a, b, fwd])
        d = dirs_cam @ R.T
        o = np.repeat(path[k][None], len(d), axis=0)
        r = scene.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))
        ids = r["primitive_ids"].numpy().astype(np.int64)
        return ids[ids != scene.INVALID_ID] if hasattr(scene, "INVALID_ID") else ids[ids < len(F)]

    start = int(rng.integers(0, max(1, len(path) // 2)))
    seen = np.zeros(len(F), bool)
    k_fwd, k_back = start, start - 1
    while areas[seen].sum() < area_fraction * total:
        if k_fwd < len(path):
            seen[seen_faces(k_fwd)] = True
            k_fwd += 1
        elif k_back >= 0:
            seen[seen_faces(k_back)] = True
            k_back -= 1
        else:
            break
    # the faces a camera glimpsed, grown to a connected patch of the wall: keep faces whose
    # centroid lies within 1.5 mm of a hit face (closes speckle holes between rays)
    cen = tri.mean(axis=1)
    hit = np.flatnonzero(seen)
    d, _ = cKDTree(cen[hit]).query(cen, distance_upper_bound=1.5)
    region = np.flatnonzero(np.isfinite(d))
    n_out = int(round(n_points * outlier_fraction))
    n_in = n_points - n_out
    p = areas[region] / areas[region].sum()
    fi = region[rng.choice(len(region), size=n_in, p=p)]
    a, b = rng.random((2, n_in))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    t = tri[fi]
    truth = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    noisy = truth + rng.normal(scale=noise_mm, size=truth.shape)
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    pad = 0.05 * (hi - lo)
    outl = rng.uniform(lo - pad, hi + pad, size=(n_out, 3))
    stacked = np.vstack([noisy, outl])
    perm = rng.permutation(n_points)
    cloud = stacked[perm]
    inl = perm < n_in
    return cloud, truth[perm[inl]], inl


def random_similarity(rng: np.random.Generator, scale_range=(0.1, 10.0), max_translation_mm: float = 50.0) -> np.ndarray:
    """Random ``T_cloud_from_ct``: log-uniform scale, uniform rotation, translation in a ball."""
    from pipeline.register.init import so3_samples

    s = float(np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]))))
    R = so3_samples(1, int(rng.integers(1 << 31)))[0]
    t = rng.normal(size=3)
    t *= max_translation_mm * rng.random() ** (1 / 3) / np.linalg.norm(t)
    return sv.make_similarity(s, R, t)
