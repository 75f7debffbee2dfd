"""A naive per-triangle closest point in pure Python (Ericson, Real-Time Collision Detection
5.1.5), used to check the numpy brute-force oracle itself on small cases."""

from __future__ import annotations

import math


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _add_scaled(a, s, d):
    return (a[0] + s * d[0], a[1] + s * d[1], a[2] + s * d[2])


def closest_point_triangle(p, a, b, c):
    """Closest point of triangle abc (non-degenerate) to p, by Voronoi regions."""
    ab, ac, ap = _sub(b, a), _sub(c, a), _sub(p, a)
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    if d1 <= 0 and d2 <= 0:
        return a
    bp = _sub(p, b)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return _add_scaled(a, d1 / (d1 - d3), ab)
    cp = _sub(p, c)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return _add_scaled(a, d2 / (d2 - d6), ac)
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return _add_scaled(b, (d4 - d3) / ((d4 - d3) + (d5 - d6)), _sub(c, b))
    denom = 1.0 / (va + vb + vc)
    v, w = vb * denom, vc * denom
    return (a[0] + ab[0] * v + ac[0] * w, a[1] + ab[1] * v + ac[1] * w, a[2] + ab[2] * v + ac[2] * w)


def closest_point_segments(p, a, b, c):
    """Closest point of the three edges of abc to p (exact for zero-area triangles)."""
    best, best_d = None, math.inf
    for s, e in ((a, b), (b, c), (c, a)):
        se = _sub(e, s)
        ee = _dot(se, se)
        t = 0.0 if ee == 0 else min(1.0, max(0.0, _dot(_sub(p, s), se) / ee))
        q = _add_scaled(s, t, se)
        d = math.dist(p, q)
        if d < best_d:
            best, best_d = q, d
    return best


def closest_distances(vertices, faces, points, *, segments_only=False):
    """Distance from each point to the mesh, one triangle at a time."""
    fn = closest_point_segments if segments_only else closest_point_triangle
    out = []
    for p in points:
        p = tuple(map(float, p))
        out.append(min(math.dist(p, fn(p, *(tuple(map(float, vertices[i])) for i in f))) for f in faces))
    return out


def exact_distance_squared(p, a, b, c):
    """Squared distance from p to triangle abc in exact rational arithmetic (the float inputs
    are converted exactly): the plane projection when its exact plane coordinates lie in the
    triangle, and the three clamped edge projections; the minimum wins."""
    from fractions import Fraction

    p, a, b, c = ([Fraction(float(x)) for x in v] for v in (p, a, b, c))

    def sub(u, v):
        return [u[i] - v[i] for i in range(3)]

    def dot(u, v):
        return sum(u[i] * v[i] for i in range(3))

    ab, ac, ap = sub(b, a), sub(c, a), sub(p, a)
    g11, g12, g22 = dot(ab, ab), dot(ab, ac), dot(ac, ac)
    det = g11 * g22 - g12 * g12
    best = None
    if det != 0:
        r1, r2 = dot(ab, ap), dot(ac, ap)
        lam, mu = (g22 * r1 - g12 * r2) / det, (g11 * r2 - g12 * r1) / det
        if lam >= 0 and mu >= 0 and lam + mu <= 1:
            r = [ap[i] - lam * ab[i] - mu * ac[i] for i in range(3)]
            best = dot(r, r)
    for s, e in ((a, b), (b, c), (c, a)):
        se = sub(e, s)
        ee = dot(se, se)
        t = Fraction(0) if ee == 0 else min(Fraction(1), max(Fraction(0), dot(sub(p, s), se) / ee))
        r = [p[i] - s[i] - t * se[i] for i in range(3)]
        v = dot(r, r)
        if best is None or v < best:
            best = v
    return best
