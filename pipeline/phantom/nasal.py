"""Procedural nasal cavity: one side of the nose (septum to lateral wall) with the inferior, middle
and superior turbinates, their meatus, and the nasopharynx behind the choana; a closed surface.

Frame (mm): x lateral (the septum is the plane x = 0, the lateral wall at x > 0), y up (the floor
of the nose at y = 0), z posterior (the nostril end at z = 0, the choana at z ~ ``length_mm``).
The air is the region where an implicit function is negative: a rounded slab between the septum
and a lateral wall that narrows upwards (the olfactory cleft), smoothly joined to an ellipsoidal
nasopharynx that spans both sides behind the septum; minus three turbinates, each a drooping
capsule along z hanging from the lateral wall, with a smooth low-amplitude relief. Marching
cubes gives the surface; faces are oriented with normals into the air (as :class:`Airway`).

The camera path is designed through the air, not taken from a centreline: entry in the vestibule,
along the common/middle meatus between the septum and the turbinates, through the choana into the
nasopharynx, and pushed away from the walls so that it keeps ``min_clearance_mm``.

Example:
    >>> cav = make_nasal_cavity(NasalConfig(voxel_mm=0.8), seed=0)
    >>> cav.faces.shape[1]
    3
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter, gaussian_filter1d, map_coordinates

from pipeline.errors import ConfigError, InputError
from pipeline.log import get_logger
from pipeline.phantom.anatomy import Airway, _Closest, _resample_polyline
from pipeline.phantom.config import NasalConfig

log = get_logger(__name__)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Smooth minimum (union of two implicit solids), blend radius ``k``."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smin(-a, -b, k)


def _capsule(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray | float) -> np.ndarray:
    """Signed distance to the capsule of segment a-b, radius r (r may vary along the segment: (N,))."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
    return d - (r(t) if callable(r) else r)


def _turbinates(cfg: NasalConfig) -> list[dict]:
    """Axis (anterior end a, posterior end b), radius and z extent of the three turbinates, mm.

    Each turbinate's medial face sits ``meatus_mm`` from the septum (the common meatus); it droops
    by ``droop_mm`` from its anterior to its posterior end.
    """
    L = cfg.length_mm
    out = []
    for name, y, r, z0, z1 in (
        ("inferior", cfg.inferior_y_mm, cfg.inferior_radius_mm, 0.12 * L, 0.86 * L),
        ("middle", cfg.middle_y_mm, cfg.middle_radius_mm, 0.28 * L, 0.88 * L),
        ("superior", cfg.superior_y_mm, cfg.superior_radius_mm, 0.55 * L, 0.9 * L),
    ):
        xc = cfg.meatus_mm + r
        out.append({"name": name, "a": np.array([xc, y + 0.5 * cfg.droop_mm, z0 + r]),
                    "b": np.array([xc, y - 0.5 * cfg.droop_mm, z1 - r]), "r": r, "z0": z0, "z1": z1})
    return out


def nasal_sdf(points: np.ndarray, cfg: NasalConfig, relief: "_Relief | None" = None) -> np.ndarray:
    """Implicit function of the air (negative inside, about mm near the wall) at ``points`` (N,3)."""
    p = np.asarray(points, np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    L, H, W = cfg.length_mm, cfg.height_mm, cfg.floor_width_mm
    top_w = cfg.cleft_width_mm
    # lateral wall: x <= W at the floor, narrowing linearly to top_w at the roof
    wall_x = W - (W - top_w) * np.clip(y / H, 0.0, 1.0)
    d_sept = -x                      # septum x = 0 (air at x > 0)
    d_lat = x - wall_x
    d_floor = -y
    d_roof = y - H * (1.0 - 0.25 * np.clip((z / L - 0.6) / 0.4, 0, 1) ** 2)  # roof slopes down at the back
    d_front = -z
    d_back = z - L
    k = cfg.blend_mm
    cavity = _smax(_smax(_smax(d_sept, d_lat, k), _smax(d_floor, d_roof, k), k), _smax(d_front, d_back, k), k)
    # nasopharynx: ellipsoid behind the choana, across the midline
    c = np.array([0.0, cfg.nasopharynx_y_mm, L + cfg.nasopharynx_radii_mm[2] * 0.55])
    rr = np.asarray(cfg.nasopharynx_radii_mm, np.float64)
    q = (p - c) / rr
    naso = (np.linalg.norm(q, axis=1) - 1.0) * rr.min()
    air = _smin(cavity, naso, 3.0 * k)
    for t in _turbinates(cfg):
        r0 = t["r"]
        # a scroll that tapers towards its anterior and posterior tips
        scroll = _capsule(p, t["a"], t["b"], lambda s, r0=r0: r0 * (0.6 + 0.4 * np.sin(np.pi * s) ** 0.5))
        # attached to the lateral wall along its length by a plate as thick as 1.2 radii
        yc = 0.5 * (t["a"][1] + t["b"][1])
        plate = np.maximum(np.maximum(t["a"][0] - x, np.abs(y - yc) - 0.6 * r0),
                           np.maximum(t["z0"] + r0 - z, z - t["z1"] + r0))
        air = _smax(air, -_smin(scroll, plate, k), k)
    if relief is not None:
        air = air + relief(p)
    return air


class _Relief:
    """Smooth random relief of the wall (mm): band-limited noise of amplitude ``relief_mm``."""

    def __init__(self, cfg: NasalConfig, seed: int):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 515]))
        self.tile = gaussian_filter(rng.standard_normal((32, 32, 32)), 2.0, mode="wrap")
        self.tile /= self.tile.std()
        self.scale = cfg.relief_scale_mm
        self.amp = cfg.relief_mm

    def __call__(self, p: np.ndarray) -> np.ndarray:
        if self.amp <= 0:
            return np.zeros(len(p))
        q = p / self.scale * 4.0
        return self.amp * map_coordinates(self.tile, q.T, order=1, mode="grid-wrap", prefilter=False)


def design_path(cfg: NasalConfig) -> np.ndarray:
    """Way points (M,3) of the endoscope path through the air: vestibule, middle meatus, choana, nasopharynx."""
    L = cfg.length_mm
    tur = _turbinates(cfg)
    inf, mid = tur[0], tur[1]
    # between the inferior turbinate's top and the middle turbinate's bottom, near the septum
    y_gap = 0.5 * ((inf["a"][1] + inf["r"]) + (mid["a"][1] - mid["r"]))
    x_gap = cfg.meatus_mm  # the mouth of the middle meatus: the septum and both turbinates >= 3 mm away
    return np.array([
        [x_gap + 1.0, y_gap, 0.03 * L],
        [x_gap + 0.5, y_gap, 0.25 * L],
        [x_gap, y_gap, 0.5 * L],
        [x_gap, y_gap, 0.8 * L],
        [x_gap * 0.5, y_gap, 1.0 * L],
        [0.0, cfg.nasopharynx_y_mm, L + cfg.nasopharynx_radii_mm[2] * 0.5],
    ])


def _clear_path(points: np.ndarray, closest: _Closest, min_clearance: float, iterations: int = 40) -> np.ndarray:
    """Push path points away from the nearest wall until they keep ``min_clearance`` (smoothly)."""
    p = points.copy()
    for _ in range(iterations):
        cp, fid, sd = closest.query(p)
        bad = sd < min_clearance
        if not bad.any():
            break
        n = closest.face_normals[fid]
        p[bad] += n[bad] * (min_clearance - sd[bad] + 0.05)[:, None] * 0.7
        p = gaussian_filter1d(p, 2.0, axis=0, mode="nearest")
    return p


def make_nasal_cavity(cfg: NasalConfig, seed: int) -> Airway:
    """The closed nasal cavity surface (mm, normals into the air) and its camera path as the centreline.

    ``radius_mm`` holds the clearance of each path point (distance to the nearest wall).
    """
    from skimage.measure import marching_cubes

    if cfg.meatus_mm < 0 or cfg.voxel_mm <= 0 or cfg.length_mm <= 10:
        raise ConfigError("nasal cavity: meatus_mm >= 0, voxel_mm > 0 and length_mm > 10 are required")
    relief = _Relief(cfg, seed)
    h = cfg.voxel_mm
    rr = np.asarray(cfg.nasopharynx_radii_mm, np.float64)
    lo = np.array([-rr[0], min(0.0, cfg.nasopharynx_y_mm - rr[1]), 0.0]) - 3.0
    hi = np.array([max(cfg.floor_width_mm, rr[0]), max(cfg.height_mm, cfg.nasopharynx_y_mm + rr[1]),
                   cfg.length_mm + 1.6 * rr[2]]) + 3.0
    axes = [np.arange(lo[k], hi[k] + h, h) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    f = np.concatenate([nasal_sdf(grid[i:i + 400_000], cfg, relief) for i in range(0, len(grid), 400_000)])
    vol = f.reshape([len(a) for a in axes])
    vol[0, :, :] = vol[-1, :, :] = vol[:, 0, :] = vol[:, -1, :] = vol[:, :, 0] = vol[:, :, -1] = 1.0  # closed
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(h, h, h))
    verts = verts + lo
    faces = faces.astype(np.int64)
    from pipeline.phantom.anatomy import _largest_component

    verts, faces = _largest_component(verts, faces)
    # orient into the air: at a point inside, the signed distance must be positive
    path = design_path(cfg)
    cl = _Closest(verts, faces)
    if np.median(cl.query(_resample_polyline(path, 2.0))[2]) < 0:
        faces = faces[:, [0, 2, 1]]
        cl = _Closest(verts, faces)
    path = _resample_polyline(path, 0.5)
    path = gaussian_filter1d(path, 4.0, axis=0, mode="nearest")
    path = _clear_path(path, cl, cfg.path_clearance_mm)
    path = _resample_polyline(path, 0.5)
    clearance = cl.query(path)[2]
    log.debug("nasal cavity: %d vertices, %d faces, path %.1f mm, clearance >= %.2f mm", len(verts), len(faces),
              np.linalg.norm(np.diff(path, axis=0), axis=1).sum(), clearance.min())
    return Airway(verts, faces, path, clearance, ["procedural-nasal"])


def meatus_probe_points(cfg: NasalConfig) -> dict[str, np.ndarray]:
    """Points (K,3) along the middle of each meatus (for tests: their clearance is half its width)."""
    tur = _turbinates(cfg)
    L = cfg.length_mm
    z = np.linspace(0.35 * L, 0.75 * L, 9)
    out = {}
    # common meatus: between the septum and the medial faces of the turbinates
    for t in tur[:2]:
        out[f"common@{t['name']}"] = np.stack([np.full_like(z, 0.5 * cfg.meatus_mm), np.full_like(z, t["a"][1] - 0.3), z], 1)
    # inferior meatus (floor to inferior turbinate), middle (inferior to middle), superior (middle to superior)
    bottoms = [0.0] + [t["a"][1] + t["r"] for t in tur[:2]]
    for t, b, name in zip(tur, bottoms, ("inferior", "middle", "superior")):
        y = 0.5 * (b + (t["a"][1] - t["r"]))
        zz = z if name != "superior" else np.linspace(0.62 * L, 0.82 * L, 5)
        # under (or over) the medial half of the turbinate, clear of the lateral wall
        out[name] = np.stack([np.full_like(zz, cfg.meatus_mm + 0.5 * t["r"]), np.full_like(zz, y), zz], 1)
    return out


def nominal_meatus_width_mm(cfg: NasalConfig) -> float:
    """The narrowest designed gap between a turbinate and its neighbour, septum or floor, mm."""
    tur = _turbinates(cfg)
    gaps = [cfg.meatus_mm, tur[0]["a"][1] - tur[0]["r"]]
    for lo_t, hi_t in zip(tur[:-1], tur[1:]):
        gaps.append((hi_t["a"][1] - hi_t["r"]) - (lo_t["a"][1] + lo_t["r"]))
    return float(min(gaps))




def air_path(vertices: np.ndarray, faces: np.ndarray, start_near: np.ndarray, *, min_clearance_mm: float = 1.5,
             voxel_mm: float = 1.0, enclosed_fraction: float = 0.6) -> np.ndarray:
    """A camera path (M,3) mm through the air enclosed by a surface that is not a tube (nasal patches).

    The air is sampled on a ``voxel_mm`` grid: a sample counts as enclosed air when at least
    ``enclosed_fraction`` of 26 rays from it hit the surface (an open patch set has gaps) and it is
    at least ``min_clearance_mm`` from the surface. The path starts at the air sample nearest to
    ``start_near`` and ends at the enclosed air sample geodesically farthest from it; between them
    it follows the route that favours clearance (Dijkstra, edge cost = length x (1 + (2 mm /
    clearance)^2)), smoothed and pushed back to ``min_clearance_mm``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components, dijkstra

    from pipeline._o3d import o3d

    off = vertices.mean(0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((vertices - off).astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    lo, hi = vertices.min(0), vertices.max(0)
    axes = [np.arange(lo[k], hi[k] + voxel_mm, voxel_mm) for k in range(3)]
    shape = tuple(len(a) for a in axes)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    clear = scene.compute_distance(o3d.core.Tensor((grid - off).astype(np.float32))).numpy().astype(np.float64)
    cand = np.nonzero(clear >= min_clearance_mm)[0]
    dirs = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = np.zeros(len(cand))
    for d in dirs:
        rays = np.concatenate([grid[cand] - off, np.broadcast_to(d, (len(cand), 3))], 1).astype(np.float32)
        hits += np.isfinite(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
    air = cand[hits >= enclosed_fraction * len(dirs)]
    if len(air) < 10:
        raise InputError("no enclosed air with the required clearance inside the mesh; cannot design a camera path")
    index = -np.ones(len(grid), np.int64)
    index[air] = np.arange(len(air))
    ijk = np.stack(np.unravel_index(air, shape), 1)
    rows, cols, w = [], [], []
    for step in [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -1, 0), (1, 0, 1), (1, 0, -1), (0, 1, 1), (0, 1, -1)]:
        nb = ijk + step
        ok = ((nb >= 0) & (nb < shape)).all(1)
        j = np.full(len(air), -1)
        j[ok] = index[np.ravel_multi_index(nb[ok].T, shape)]
        ok &= j >= 0
        length = voxel_mm * np.linalg.norm(step)
        c = 0.5 * (clear[air[ok]] + clear[air[j[ok]]])
        rows.append(np.nonzero(ok)[0])
        cols.append(j[ok])
        w.append(length * (1.0 + (2.0 / c) ** 2))
    n = len(air)
    G = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    G = G + G.T
    s = int(np.argmin(np.linalg.norm(grid[air] - start_near, axis=1)))
    _, lab = connected_components(G, directed=False)
    dist, pred = dijkstra(G, indices=s, return_predecessors=True)
    reach = np.isfinite(dist) & (lab == lab[s])
    # farthest by path length along the route (the weighted distance prefers wide passages)
    e = int(np.argmax(np.where(reach, dist, -1)))
    chain = [e]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    pts = grid[air[np.array(chain[::-1])]]
    pts = _resample_polyline(gaussian_filter1d(_resample_polyline(pts, 0.5), 6.0, axis=0, mode="nearest"), 0.5)
    if np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() < 10.0:
        raise InputError("the enclosed air route is shorter than 10 mm; cannot design a camera path")
    cl = _Closest(vertices, faces)
    return _clear_path(pts, cl if np.median(cl.query(pts)[2]) > 0 else _Flipped(cl), min_clearance_mm)


class _Flipped:
    """A :class:`_Closest` with the sign (and normals) reversed (for meshes oriented outwards)."""

    def __init__(self, cl: _Closest):
        self.cl = cl
        self.face_normals = -cl.face_normals

    def query(self, p):
        cp, fid, sd = self.cl.query(p)
        return cp, fid, -sd
