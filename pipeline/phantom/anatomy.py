"""Phantom anatomy: a procedural airway in mm, or any tube-like mesh with its centreline.

Conventions of :class:`Airway` (everything in millimetres, one frame = the CT frame):

* ``vertices_mm`` (V,3) float64, ``faces`` (F,3) int64 with a consistent orientation such that
  the right-hand face normal ``cross(v1 - v0, v2 - v0)`` points INTO the lumen (towards the air
  the endoscope flies through). The surface is an open tube (open at its entry and deep ends).
* ``centerline_mm`` (M,3), ordered from the entry (where the endoscope comes in) to the deep end,
  resampled at a uniform arc-length step; ``radius_mm`` (M,) is the inscribed radius there: the
  distance from the centreline point to the nearest wall point.

Example:
    >>> aw = make_airway(AirwayConfig(target_triangles=20_000), seed=0)
    >>> aw.faces.shape[0] <= 21_000, aw.centerline_mm.shape[1]
    (True, 3)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from pipeline.errors import InputError
from pipeline.io.mesh import check_units, read_mesh
from pipeline.log import get_logger
from pipeline.phantom.config import AirwayConfig

log = get_logger(__name__)

UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@dataclass
class Airway:
    """A tube-like airway surface (normals into the lumen) and its centreline, in mm."""

    vertices_mm: np.ndarray
    """(V,3) float64 vertex positions, mm."""
    faces: np.ndarray
    """(F,3) int64 triangles; normals (right-hand rule) point into the lumen."""
    centerline_mm: np.ndarray
    """(M,3) float64 centreline from the entry to the deep end, uniform arc-length step, mm."""
    radius_mm: np.ndarray
    """(M,) float64 inscribed lumen radius at each centreline point, mm."""
    source: list[str] = field(default_factory=list)
    """Where it came from: ``["procedural"]`` or the mesh file paths."""

    @property
    def face_normals(self) -> np.ndarray:
        """(F,3) unit face normals (into the lumen)."""
        v = self.vertices_mm
        n = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    @property
    def centerline_length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.centerline_mm, axis=0), axis=1).sum())

    def save_ply(self, path: str | Path) -> Path:
        """Write the mesh (mm, vertex normals into the lumen) as binary PLY, atomically."""
        from pipeline._o3d import o3d
        from pipeline.io.ply import write_mesh_f64

        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices_mm), o3d.utility.Vector3iVector(self.faces.astype(np.int32))
        )
        mesh.compute_vertex_normals()  # Open3D's normals, as the phantom's CT mesh always had
        return write_mesh_f64(path, np.asarray(mesh.vertices), np.asarray(mesh.triangles), np.asarray(mesh.vertex_normals))


# ----------------------------------------------------------------------------- geometry helpers


def _resample_polyline(points: np.ndarray, step: float) -> np.ndarray:
    """Resample an ordered polyline at a uniform arc-length ``step`` (keeps both ends)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(round(s[-1] / step)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(3)], axis=1)


def _tangents(points: np.ndarray) -> np.ndarray:
    t = np.gradient(points, axis=0)
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


def _rotation_minimizing_frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangent, normal, binormal (each (M,3)) by the double-reflection method (Wang et al. 2008)."""
    t = _tangents(points)
    n = np.zeros_like(t)
    a = np.array([1.0, 0.0, 0.0]) if abs(t[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    n0 = a - t[0] * (a @ t[0])
    n[0] = n0 / np.linalg.norm(n0)
    for i in range(len(points) - 1):
        v1 = points[i + 1] - points[i]
        c1 = v1 @ v1
        if c1 < 1e-24:
            n[i + 1] = n[i]
            continue
        rl = n[i] - (2.0 / c1) * (v1 @ n[i]) * v1
        tl = t[i] - (2.0 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - tl
        c2 = v2 @ v2
        ni = rl - (2.0 / c2) * (v2 @ rl) * v2 if c2 > 1e-24 else rl
        ni -= t[i + 1] * (ni @ t[i + 1])
        n[i + 1] = ni / np.linalg.norm(ni)
    b = np.cross(t, n)
    return t, n, b


class _Closest:
    """Closest points / signed distance to a triangle mesh (Open3D, local float32 frame)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from pipeline._o3d import o3d

        self.offset = vertices.mean(axis=0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor((vertices - self.offset).astype(np.float32)),
            o3d.core.Tensor(faces.astype(np.uint32)),
        )
        v = vertices
        n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(closest points (N,3), face ids (N,), signed distance (N,), positive inside the lumen)."""
        from pipeline._o3d import o3d

        q = o3d.core.Tensor((points - self.offset).astype(np.float32))
        ans = self.scene.compute_closest_points(q)
        cp = ans["points"].numpy().astype(np.float64) + self.offset
        fid = ans["primitive_ids"].numpy().astype(np.int64)
        d = points - cp
        dist = np.linalg.norm(d, axis=1)
        sign = np.sign(np.einsum("ij,ij->i", d, self.face_normals[fid]))
        sign[sign == 0] = 1.0
        return cp, fid, dist * sign


def _inscribed_radius(vertices: np.ndarray, faces: np.ndarray, centerline: np.ndarray) -> np.ndarray:
    return np.abs(_Closest(vertices, faces).query(centerline)[2])


# ----------------------------------------------------------------------------- procedural airway


def _branch_centerline(rng: np.random.Generator, cfg: AirwayConfig, start: np.ndarray, direction: np.ndarray,
                       length: float, bend: float) -> np.ndarray:
    """A smoothly bent centreline from ``start`` heading ``direction`` (unit), dense 0.25 mm."""
    d = direction / np.linalg.norm(direction)
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - d * (a @ d)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    u = np.linspace(0.0, 1.0, max(int(length / 0.25), 8) + 1)
    phase = rng.uniform(0, 2 * np.pi)
    # lateral offsets with zero slope at the entry: a main bend plus a gentle S component
    ax = bend * (1 - np.cos(np.pi * u)) / 2
    ay = 0.35 * bend * np.sin(np.pi * u) ** 2 * np.sin(phase + np.pi * u)
    c, s = np.cos(phase), np.sin(phase)
    lat1, lat2 = c * ax - s * ay, s * ax + c * ay
    pts = start + np.outer(u * length, d) + np.outer(lat1, e1) + np.outer(lat2, e2)
    return _resample_polyline(pts, 0.25)


def _radius_profile(rng: np.random.Generator, cfg: AirwayConfig, u: np.ndarray, r0: float, r1: float) -> np.ndarray:
    """Tapering radius r0 -> r1 with smooth low-frequency variation (relative ``radius_variation``)."""
    r = r0 + (r1 - r0) * u
    var = np.zeros_like(u)
    for k in range(1, 4):
        var += rng.uniform(-1, 1) / k * np.sin(2 * np.pi * k * u + rng.uniform(0, 2 * np.pi))
    var /= max(np.abs(var).max(), 1e-9)
    return r * (1.0 + cfg.radius_variation * var)


def _sweep_tube(centerline: np.ndarray, radius_fn, n_theta: int, ring_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices/faces of a tube swept along ``centerline`` with rings every ``ring_step`` mm.

    ``radius_fn(s (R,), theta (T,)) -> (R,T)`` radius in mm. Faces are oriented into the lumen.
    """
    ring = _resample_polyline(centerline, ring_step)
    seg = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t, n, b = _rotation_minimizing_frames(ring)
    theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    r = radius_fn(s, theta)  # (R,T)
    dirs = np.cos(theta)[None, :, None] * n[:, None, :] + np.sin(theta)[None, :, None] * b[:, None, :]
    verts = ring[:, None, :] + r[..., None] * dirs
    R, T = r.shape
    idx = np.arange(R * T).reshape(R, T)
    a = idx[:-1, :]
    bb = idx[:-1, np.r_[1:T, 0]]
    c = idx[1:, :]
    d = idx[1:, np.r_[1:T, 0]]
    # with theta increasing counter-clockwise about the tangent, (a, c, b) has its normal pointing
    # towards the axis, i.e. into the lumen (checked in tests)
    f = np.concatenate([np.stack([a, c, bb], -1).reshape(-1, 3), np.stack([bb, c, d], -1).reshape(-1, 3)])
    return verts.reshape(-1, 3), f.astype(np.int64)


def make_airway(cfg: AirwayConfig, seed: int) -> Airway:
    """Build the procedural airway: a bent, tapering open tube (optionally bifurcating), in mm.

    The entry is at the origin heading +z. Deterministic for ``(cfg, seed)``.

    Args:
        cfg: shape and resolution (``target_triangles``).
        seed: random seed of the shape variations.

    Returns:
        :class:`Airway` with normals into the lumen and the centreline entry -> deep end
        (for a bifurcation: entry -> carina -> the first (wider) child branch).
    """
    if cfg.length_mm <= 0 or cfg.entry_radius_mm <= 0 or cfg.deep_radius_mm <= 0:
        raise InputError("airway length and radii must be positive")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 4242]))
    if cfg.bifurcation:
        return _make_bifurcation(cfg, rng)
    cl = _branch_centerline(rng, cfg, np.zeros(3), np.array([0.0, 0.0, 1.0]), cfg.length_mm, cfg.bend_mm)
    L = float(np.linalg.norm(np.diff(cl, axis=0), axis=1).sum())
    # angular shape: slight ellipse plus a few smooth bumps, varying along the tube
    ell = rng.uniform(0.5, 1.0) * cfg.ellipticity
    ell_phase = rng.uniform(0, np.pi)
    bumps = [(k, rng.uniform(-1, 1) * cfg.bump_amplitude / k, rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 2.0))
             for k in (3, 4, 5)]
    prof_seed = int(rng.integers(2**31))

    def radius_fn(s, theta):
        u = s / L
        r = _radius_profile(np.random.default_rng(prof_seed), cfg, u, cfg.entry_radius_mm, cfg.deep_radius_mm)
        shape = 1.0 + ell * np.cos(2 * (theta[None, :] - ell_phase - 0.5 * u[:, None]))
        for k, amp, ph, fr in bumps:
            shape += amp * np.cos(k * theta[None, :] + ph + 2 * np.pi * fr * u[:, None])
        rr = r[:, None] * shape
        if cfg.ring_amplitude_mm > 0:
            rr += cfg.ring_amplitude_mm * np.cos(np.pi * s / cfg.ring_spacing_mm)[:, None] ** 4
        return rr

    r_mean = 0.5 * (cfg.entry_radius_mm + cfg.deep_radius_mm)
    # quads with aspect ~1: 2 * (L/step) * (2 pi r/step) = target  ->  step
    step = math.sqrt(2 * L * 2 * math.pi * r_mean / max(cfg.target_triangles, 200))
    n_theta = max(int(round(2 * math.pi * r_mean / step)), 12)
    ring_step = L / max(int(cfg.target_triangles / (2 * n_theta)), 4)
    verts, faces = _sweep_tube(cl, radius_fn, n_theta, ring_step)
    centerline = _resample_polyline(cl, cfg.centerline_step_mm)
    radius = _inscribed_radius(verts, faces, centerline)
    log.debug("procedural airway: %d vertices, %d faces, length %.1f mm", len(verts), len(faces), L)
    return Airway(verts, faces, centerline, radius, ["procedural"])


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _make_bifurcation(cfg: AirwayConfig, rng: np.random.Generator) -> Airway:
    """Trachea-like parent splitting into two children: implicit union + marching cubes."""
    from scipy.spatial import cKDTree
    from skimage.measure import marching_cubes

    frac = cfg.bifurcation_at
    parent = _branch_centerline(rng, cfg, np.zeros(3), np.array([0.0, 0.0, 1.0]), cfg.length_mm * frac,
                                cfg.bend_mm * frac)
    t_end = _tangents(parent)[-1]
    a = np.array([1.0, 0.0, 0.0]) if abs(t_end[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - t_end * (a @ t_end)
    e1 /= np.linalg.norm(e1)
    half = math.radians(cfg.bifurcation_angle_deg) / 2
    r_carina = cfg.entry_radius_mm + (cfg.deep_radius_mm - cfg.entry_radius_mm) * frac
    child_len = cfg.length_mm * (1 - frac)
    branches = [parent]
    radii = []
    u_p = np.linspace(0, 1, len(parent))
    radii.append(_radius_profile(rng, cfg, u_p, cfg.entry_radius_mm, r_carina))
    for sgn, scale in ((1.0, 1.0), (-1.0, 0.85)):  # first child wider (right main bronchus)
        d = math.cos(half * (1.3 if sgn < 0 else 0.7)) * t_end + sgn * math.sin(half * (1.3 if sgn < 0 else 0.7)) * e1
        start = parent[-1] - t_end * r_carina * 0.5
        ch = _branch_centerline(rng, cfg, start, d, child_len * scale, cfg.bend_mm * 0.2)
        branches.append(ch)
        radii.append(_radius_profile(rng, cfg, np.linspace(0, 1, len(ch)), r_carina * 0.75 * scale,
                                     cfg.deep_radius_mm * scale))
    # extend every open end straight by a few mm so that the implicit surface is open there
    ext = 4.0
    ends = [(parent[0], -_tangents(parent)[0])] + [(b[-1], _tangents(b)[-1]) for b in branches[1:]]
    pts, rad = [], []
    for b, r in zip(branches, radii):
        pts.append(b)
        rad.append(r)
    for (p, t), r in zip(ends, (radii[0][0], radii[1][-1], radii[2][-1])):
        e = p + np.outer(np.linspace(0.25, ext + 2 * r, int((ext + 2 * r) / 0.25)), t)
        pts.append(e)
        rad.append(np.full(len(e), r))
    # per branch distance field: distance to dense samples minus local radius; smooth union
    r_max = max(r.max() for r in rad)
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - r_max - 2, allp.max(0) + r_max + 2
    area = sum(2 * math.pi * r.mean() * len(b) * 0.25 for b, r in zip(branches, radii))
    h = max(math.sqrt(2.8 * area / max(cfg.target_triangles, 200)), 0.15)
    axes = [np.arange(lo[k], hi[k] + h, h) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    groups = [(pts[0], rad[0], pts[3], rad[3]), (pts[1], rad[1], pts[4], rad[4]), (pts[2], rad[2], pts[5], rad[5])]
    f = None
    for bp, br, ep, er in groups:
        P = np.concatenate([bp, ep])
        Rr = np.concatenate([br, er])
        dist, i = cKDTree(P).query(grid, workers=-1)
        fi = dist - Rr[i]
        f = fi if f is None else _smooth_min(f, fi, cfg.bifurcation_blend_mm)
    vol = f.reshape([len(a) for a in axes])
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(h, h, h))
    verts = verts + lo
    faces = faces.astype(np.int64)
    # cut the extensions: drop faces beyond the end planes
    cen = verts[faces].mean(1)
    keep = np.ones(len(faces), bool)
    for (p, t), r in zip(ends, (radii[0][0], radii[1][-1], radii[2][-1])):
        beyond = ((cen - p) @ t > 0) & (np.linalg.norm(cen - p, axis=1) < 3 * r + ext + 4)
        keep &= ~beyond
    faces = faces[keep]
    used = np.unique(faces)
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(len(used))
    verts, faces = verts[used], remap[faces]
    verts, faces = _largest_component(verts, faces)
    main = np.concatenate([parent, branches[1]])
    centerline = _resample_polyline(_smooth_path(main, 4.0), cfg.centerline_step_mm)
    faces = _orient_into_lumen(verts, faces, np.concatenate(branches))
    radius = _inscribed_radius(verts, faces, centerline)
    log.debug("bifurcating airway: %d vertices, %d faces", len(verts), len(faces))
    return Airway(verts, faces, centerline, radius, ["procedural-bifurcation"])


def _smooth_path(points: np.ndarray, sigma_mm: float) -> np.ndarray:
    p = _resample_polyline(points, 0.5)
    out = gaussian_filter1d(p, sigma_mm / 0.5, axis=0, mode="nearest")
    out[0], out[-1] = p[0], p[-1]
    return out


def _largest_component(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=False)
    comps = m.split(only_watertight=False)
    if len(comps) <= 1:
        return verts, faces
    big = max(comps, key=lambda c: len(c.faces))
    return np.asarray(big.vertices, np.float64), np.asarray(big.faces, np.int64)


def _orient_into_lumen(verts: np.ndarray, faces: np.ndarray, axis_points: np.ndarray) -> np.ndarray:
    """Flip each connected component whose normals mostly point away from ``axis_points``."""
    import trimesh
    from scipy.spatial import cKDTree

    m = trimesh.Trimesh(verts, faces, process=False)
    labels = trimesh.graph.connected_component_labels(m.face_adjacency, node_count=len(faces))
    cen = m.triangles_center
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    _, i = cKDTree(axis_points).query(cen)
    score = np.einsum("ij,ij->i", n, axis_points[i] - cen)
    faces = faces.copy()
    for lab in np.unique(labels):
        sel = labels == lab
        if score[sel].sum() < 0:
            faces[sel] = faces[sel][:, [0, 2, 1]]
    return faces


# ----------------------------------------------------------------------------- given meshes


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices, faces)`` in the file's units, through every command's one mesh reader."""
    if not path.is_file():
        raise InputError(f"mesh file {path} not found; pass --mesh FILE (STL, PLY, OBJ, OFF, VTK or VTP, optionally .gz)")
    return read_mesh(path, "mm")  # the file's own units: the caller scales


def load_airway_mesh(paths: list[str | Path] | str | Path, units: str = "mm", *, cfg: AirwayConfig | None = None
                     ) -> Airway:
    """Load and merge tube-like surface patches (e.g. pharynx + larynx + trachea) into an Airway.

    Vertices are scaled to mm (the frame is kept: mm = units * scale), coincident vertices
    merged, and each connected patch oriented with normals into the lumen. The centreline is
    computed from the mesh: cross-section centroids along the principal axis, refined with
    sections perpendicular to the local tangent, smoothed, and pushed inside the lumen. It
    starts at the end nearest to the first file's patch (list the files entry first).

    Args:
        paths: one or more mesh files (STL, PLY, OBJ, OFF, VTK, VTP, optionally .gz).
        units: 'mm', 'cm' or 'm'.
        cfg: centreline step (``centerline_step_mm``); defaults to :class:`AirwayConfig`.
    """
    cfg = cfg or AirwayConfig()
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError("no mesh file given")
    if units not in UNITS_TO_MM:
        raise InputError(f"units {units!r} unknown; use one of {', '.join(UNITS_TO_MM)}")
    scale = UNITS_TO_MM[units]
    vs, fs, first_centroid, off = [], [], None, 0
    for p in paths:
        v, f = _read_mesh(p)
        v = v * scale
        if first_centroid is None:
            first_centroid = v.mean(0)
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    verts, faces = np.concatenate(vs), np.concatenate(fs)
    for w in check_units(verts.max(axis=0) - verts.min(axis=0), units, ", ".join(p.name for p in paths)):
        log.warning("%s", w)  # the ct stage's unit checks: a mesh in the wrong units raises
    verts, faces = _merge_vertices(verts, faces)
    centerline = compute_centerline(verts, faces, step_mm=cfg.centerline_step_mm, start_near=first_centroid)
    faces = _orient_into_lumen(verts, faces, centerline)
    centerline = _push_inside(verts, faces, centerline)
    centerline = _resample_polyline(centerline, cfg.centerline_step_mm)
    radius = _inscribed_radius(verts, faces, centerline)
    # the section centroids near the open ends drift onto the rim: trim where the lumen collapses
    ok = np.nonzero(radius >= 0.35 * np.median(radius))[0]
    if len(ok) >= 2:
        centerline, radius = centerline[ok[0]:ok[-1] + 1], radius[ok[0]:ok[-1] + 1]
    log.info("loaded airway mesh %s: %d vertices, %d faces, centreline %.0f mm",
             ", ".join(p.name for p in paths), len(verts), len(faces),
             np.linalg.norm(np.diff(centerline, axis=0), axis=1).sum())
    return Airway(verts, faces, centerline, radius, [str(p) for p in paths])


def _merge_vertices(verts: np.ndarray, faces: np.ndarray, tol: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (default 2 % of the median edge), drop degenerate and
    duplicated faces and components of fewer than 10 faces (stray triangles)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if tol is None:
        e = np.linalg.norm(verts[faces[:, 1]] - verts[faces[:, 0]], axis=1)
        tol = 0.02 * float(np.median(e))
    pairs = cKDTree(verts).query_pairs(tol, output_type="ndarray")
    n = len(verts)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else coo_matrix((n, n))
    _, inv = connected_components(g, directed=False)
    _, first = np.unique(inv, return_index=True)
    nv = verts[first]
    nf = inv[faces]
    ok = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf = nf[ok]
    _, uf = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    nf = nf[np.sort(uf)]
    # drop tiny edge-connected components (stray triangles) and unused vertices
    import trimesh

    m = len(nv)
    tm = trimesh.Trimesh(nv, nf, process=False)
    lab = trimesh.graph.connected_component_labels(tm.face_adjacency, node_count=len(nf))
    size = np.bincount(lab)
    nf = nf[size[lab] >= 10]
    used = np.unique(nf)
    remap = -np.ones(m, np.int64)
    remap[used] = np.arange(len(used))
    return nv[used], remap[nf]


def compute_centerline(verts: np.ndarray, faces: np.ndarray, *, step_mm: float = 1.0,
                       start_near: np.ndarray | None = None, iterations: int = 3) -> np.ndarray:
    """Centreline of a tube-like mesh (M,3): section centroids along its axis, refined and smoothed.

    1. area-weighted face centroids binned along the principal axis -> initial curve;
    2. ``iterations`` times: for each curve point, the centroid of the surface within a slab
       perpendicular to the local tangent and near the point (one cross-section), then smoothing.
    """
    from scipy.spatial import cKDTree

    tri = verts[faces]
    cen = tri.mean(1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    mu = np.average(cen, axis=0, weights=area)
    cov = np.cov((cen - mu).T, aweights=area)
    axis = np.linalg.eigh(cov)[1][:, -1]
    proj = (cen - mu) @ axis
    bin_w = 3.0
    edges = np.arange(proj.min(), proj.max() + bin_w, bin_w)
    idx = np.clip(np.digitize(proj, edges) - 1, 0, len(edges) - 2)
    pts = []
    for b in range(len(edges) - 1):
        sel = idx == b
        if area[sel].sum() > 0:
            pts.append(np.average(cen[sel], axis=0, weights=area[sel]))
    curve = np.asarray(pts)
    if len(curve) < 3:
        raise InputError("mesh is too small or not tube-like: cannot compute a centreline")
    curve = _smooth_path(curve, 3.0)
    tree = cKDTree(cen)
    for _ in range(iterations):
        curve = _resample_polyline(curve, 1.0)
        t = _tangents(gaussian_filter1d(curve, 3.0, axis=0, mode="nearest"))
        # local radius estimate: distance to nearest surface
        rad = tree.query(curve)[0]
        new = curve.copy()
        for i, (p, ti) in enumerate(zip(curve, t)):
            cand = tree.query_ball_point(p, r=max(3.0 * rad[i], 4.0))
            if not cand:
                continue
            c = cen[cand]
            w = area[cand]
            dz = (c - p) @ ti
            sel = np.abs(dz) < 1.0
            if w[sel].sum() <= 0:
                continue
            c, w = c[sel], w[sel]
            # cross-section: keep the part closest to p (drop other loops of a bent tube)
            dr = np.linalg.norm(c - p, axis=1)
            keep = dr < 2.0 * np.median(dr)
            if w[keep].sum() > 0:
                q = np.average(c[keep], axis=0, weights=w[keep])
                new[i] = q - ti * ((q - p) @ ti)  # move within the section plane only
        curve = _smooth_path(new, 3.0)
    if start_near is not None and np.linalg.norm(curve[-1] - start_near) < np.linalg.norm(curve[0] - start_near):
        curve = curve[::-1]
    return _resample_polyline(curve, step_mm)


def _push_inside(verts: np.ndarray, faces: np.ndarray, curve: np.ndarray, min_fraction: float = 0.5,
                 iterations: int = 10) -> np.ndarray:
    """Move centreline points that are outside the lumen or too near the wall inwards."""
    cl = _Closest(verts, faces)
    curve = curve.copy()
    for _ in range(iterations):
        cp, fid, sd = cl.query(curve)
        r_local = gaussian_filter1d(np.abs(sd), 5.0, mode="nearest")
        target = min_fraction * r_local
        bad = sd < target
        if not bad.any():
            break
        n = cl.face_normals[fid[bad]]
        curve[bad] = cp[bad] + n * target[bad][:, None]
        curve = _smooth_path(curve, 1.0)
    return curve


# ----------------------------------------------------------------------------- open ends


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Closed boundary loops (vertex index arrays) of a mesh, each in the faces' half-edge order."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = e[:, 0] * (int(faces.max()) + 1) + e[:, 1]
    rkey = e[:, 1] * (int(faces.max()) + 1) + e[:, 0]
    border = e[~np.isin(key, rkey)]
    nxt: dict[int, list[int]] = {}
    for a, b in border:
        nxt.setdefault(int(a), []).append(int(b))
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        cur = start
        while True:
            outs = nxt.get(cur)
            if not outs:
                break
            n = outs.pop()
            if not outs:
                del nxt[cur]
            if n == start:
                break
            loop.append(n)
            cur = n
        if len(loop) >= 3:
            loops.append(np.asarray(loop, np.int64))
    return loops


def cap_open_ends(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Close every boundary loop with a fan around its centroid, orientation consistent with the mesh.

    Returns (vertices, faces, number of caps). Cap faces keep the normals into the lumen, so the
    capped mesh encloses the lumen (used to make the CT lumen a closed air region).
    """
    loops = boundary_loops(faces)
    vs, fs = [vertices], [faces]
    n = len(vertices)
    for loop in loops:
        c = n
        vs.append(vertices[loop].mean(0, keepdims=True))
        n += 1
        a, b = loop, np.roll(loop, -1)
        # the mesh walks the boundary a -> b; the cap must walk b -> a
        fs.append(np.stack([b, a, np.full(len(a), c)], 1))
    return np.concatenate(vs), np.concatenate(fs).astype(np.int64), len(loops)
