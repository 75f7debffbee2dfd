"""Brute-force closest points in plain numpy: the oracle of the tests.

Deliberately a different method from the C++ core: for every (query, triangle) pair it solves
the seed's least-squares system for the plane coordinates (lambda, mu) and keeps the point
a + lambda ab + mu ac when it falls inside the triangle; the three clamped edge projections are
always candidates too, and the minimum over the candidates wins (so zero-area triangles need no
special case, and an ill-conditioned solve on a needle can only lose to the exact edges). Vectorised over chunks of queries x all triangles.
"""

from __future__ import annotations

import numpy as np

from ._api import ClosestPointResult, _as_faces, _as_xyz

__all__ = ["closest_points_bruteforce"]


def _segment(ap: np.ndarray, e: np.ndarray):
    """Clamped projection onto segments: ap (m, F, 3) from the start, e (F, 3); -> t, d2."""
    ee = np.einsum("fk,fk->f", e, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("mfk,fk->mf", ap, e) / ee
    t = np.where(ee > 0, np.clip(t, 0.0, 1.0), 0.0)
    r = ap - t[..., None] * e
    return t, np.einsum("mfk,mfk->mf", r, r)


def closest_points_bruteforce(vertices, faces, points, *, chunk_pairs: int = 2_000_000) -> ClosestPointResult:
    """Closest point on the mesh for each query by testing every triangle.

    Args:
        vertices: (V, 3) coordinates.
        faces: (F, 3) vertex indices.
        points: (N, 3) queries.
        chunk_pairs: work size of one vectorised chunk (queries x faces).

    Returns:
        ClosestPointResult (points, distances, faces, barycentric); ties go to the lowest face.
    """
    v = _as_xyz(vertices, "vertices", allow_empty=False)
    f = _as_faces(faces, v.shape[0])
    p = _as_xyz(points, "points", allow_empty=True)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    ab, ac, bc = b - a, c - a, c - b
    # Plane coordinates by least squares: [ab.ab ab.ac; ab.ac ac.ac] [l m] = [ab.ap ac.ap].
    g11 = np.einsum("fk,fk->f", ab, ab)
    g12 = np.einsum("fk,fk->f", ab, ac)
    g22 = np.einsum("fk,fk->f", ac, ac)
    det = g11 * g22 - g12 * g12
    normal = np.cross(ab, ac)
    nlen = np.linalg.norm(normal, axis=1)
    emax = np.maximum(np.maximum(g11, g22), np.einsum("fk,fk->f", bc, bc))
    planar = nlen > 1e-12 * emax
    unit_n = np.where(planar[:, None], normal / np.where(planar, nlen, 1.0)[:, None], 0.0)

    n = p.shape[0]
    out_pts = np.empty((n, 3))
    out_d = np.empty(n)
    out_f = np.empty(n, dtype=np.int64)
    out_b = np.empty((n, 3))
    m = max(1, chunk_pairs // max(1, f.shape[0]))
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN plane coordinates of zero-area faces
        _run_chunks(p, a, b, ab, ac, bc, g11, g12, g22, det, planar, unit_n, m, out_pts, out_d, out_f, out_b)
    return ClosestPointResult(points=out_pts, distances=out_d, faces=out_f, barycentric=out_b)


def _run_chunks(p, a, b, ab, ac, bc, g11, g12, g22, det, planar, unit_n, m, out_pts, out_d, out_f, out_b):
    n = p.shape[0]
    rows = np.arange(m)
    for s in range(0, n, m):
        q = p[s : s + m]
        k = q.shape[0]
        ap = q[:, None, :] - a[None]
        bp = q[:, None, :] - b[None]
        t_ab, d_ab = _segment(ap, ab)
        t_bc, d_bc = _segment(bp, bc)
        t_ac, d_ac = _segment(ap, ac)
        r1 = np.einsum("mfk,fk->mf", ap, ab)
        r2 = np.einsum("mfk,fk->mf", ap, ac)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (g22 * r1 - g12 * r2) / det
            mu = (g11 * r2 - g12 * r1) / det
        inside = planar[None] & (lam >= 0) & (mu >= 0) & (lam + mu <= 1)
        # The face candidate is the actual point a + lam ab + mu ac, so an ill-conditioned
        # solve (needles) can only give a point of the triangle that is too far, never a
        # distance that is too short; the exact edges then win.
        lam0, mu0 = np.where(inside, lam, 0.0), np.where(inside, mu, 0.0)
        res = ap - lam0[..., None] * ab[None] - mu0[..., None] * ac[None]
        d_face = np.where(inside, np.einsum("mfk,mfk->mf", res, res), np.inf)
        cand = np.stack([d_face, d_ab, d_bc, d_ac])  # (4, k, F)
        which = np.argmin(cand, axis=0)
        d2 = np.take_along_axis(cand, which[None], 0)[0]
        best = np.argmin(d2, axis=1)
        r = rows[:k]
        w = which[r, best]
        qa = a[best]
        pts = np.empty((k, 3))
        bary = np.zeros((k, 3))
        # face
        sel = w == 0
        lb, mb = lam[r, best][sel], mu[r, best][sel]
        pts[sel] = qa[sel] + lb[:, None] * ab[best][sel] + mb[:, None] * ac[best][sel]
        bary[sel] = np.stack([1 - lb - mb, lb, mb], 1)
        # edges: ab (corners 0,1), bc (1,2), ac (0,2)
        for code, t_e, start, e, i0, i1 in (
            (1, t_ab, qa, ab, 0, 1),
            (2, t_bc, b[best], bc, 1, 2),
            (3, t_ac, qa, ac, 0, 2),
        ):
            sel = w == code
            t = t_e[r, best][sel]
            pts[sel] = start[sel] + t[:, None] * e[best][sel]
            bary[sel, i0] = 1 - t
            bary[sel, i1] = t
        out_pts[s : s + k] = pts
        out_d[s : s + k] = np.sqrt(d2[r, best])
        out_f[s : s + k] = best
        out_b[s : s + k] = bary
