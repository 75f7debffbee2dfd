// Small geometry kernels of the closest-point engine: closest point on a segment and on a
// triangle (exact for degenerate triangles), the seed's enclosing sphere of a triangle, and the
// eigen-decomposition of a symmetric 3x3 matrix (covariance frames).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>

namespace spatial {

inline double dot3(const double* a, const double* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

inline void cross3(const double* a, const double* b, double* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// Closest point of segment [0, e] to the point d (both relative to the segment start).
// Returns the parameter t in [0, 1]; a zero-length segment gives t = 0.
inline double segment_param(const double* d, const double* e) {
  const double ee = dot3(e, e);
  if (!(ee > 0.0)) return 0.0;
  const double t = dot3(d, e) / ee;
  return t <= 0.0 ? 0.0 : (t >= 1.0 ? 1.0 : t);
}

// Result of a point-triangle query: squared distance, closest point, barycentric coordinates
// (weights of corners a, b, c).
struct TriHit {
  double d2;
  double point[3];
  double bary[3];
};

// Closest point of the union of the three edges (the whole triangle when it has zero area).
inline void closest_on_edges(const double* p, const double* a, const double* b, const double* c,
                             TriHit& hit) {
  const double* starts[3] = {a, b, c};
  const double* ends[3] = {b, c, a};
  hit.d2 = INFINITY;
  for (int k = 0; k < 3; ++k) {
    const double* s = starts[k];
    const double* e = ends[k];
    const double d[3] = {p[0] - s[0], p[1] - s[1], p[2] - s[2]};
    const double se[3] = {e[0] - s[0], e[1] - s[1], e[2] - s[2]};
    const double t = segment_param(d, se);
    const double r[3] = {d[0] - t * se[0], d[1] - t * se[1], d[2] - t * se[2]};
    const double d2 = dot3(r, r);
    if (d2 < hit.d2) {
      hit.d2 = d2;
      for (int i = 0; i < 3; ++i) hit.point[i] = s[i] + t * se[i];
      double w[3] = {0.0, 0.0, 0.0};
      w[k] = 1.0 - t;
      w[(k + 1) % 3] = t;
      hit.bary[0] = w[0];
      hit.bary[1] = w[1];
      hit.bary[2] = w[2];
    }
  }
}

// Closest point on triangle (a, b, c) to p.  `n` is the unit normal, or (0, 0, 0) for a
// triangle too thin to have a reliable plane (then the triangle is the union of its edges).
// Voronoi-region classification as in Ericson, "Real-Time Collision Detection" 5.1.5, with
// every division guarded (zero-length edges) and the face distance taken from the stored
// plane (accurate for needles, where Ericson's scaled barycentrics lose precision).
__attribute__((always_inline)) inline void closest_on_triangle(const double* p, const double* a, const double* b,
                                const double* c, const double* n, TriHit& hit) {
  if (n[0] == 0.0 && n[1] == 0.0 && n[2] == 0.0) {
    closest_on_edges(p, a, b, c, hit);
    return;
  }
  const double ab[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  const double ac[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
  const double ap[3] = {p[0] - a[0], p[1] - a[1], p[2] - a[2]};
  const double d1 = dot3(ab, ap), d2 = dot3(ac, ap);
  auto set_vertex = [&](const double* v, const double* vp, int k) {
    hit.d2 = dot3(vp, vp);
    for (int i = 0; i < 3; ++i) hit.point[i] = v[i];
    hit.bary[0] = hit.bary[1] = hit.bary[2] = 0.0;
    hit.bary[k] = 1.0;
  };
  // The residual r = p - (start + t * e) computed from start-relative vectors.
  auto set_edge = [&](const double* s, const double* sp, const double* e, double t, int k0,
                      int k1) {
    const double r[3] = {sp[0] - t * e[0], sp[1] - t * e[1], sp[2] - t * e[2]};
    hit.d2 = dot3(r, r);
    for (int i = 0; i < 3; ++i) hit.point[i] = s[i] + t * e[i];
    hit.bary[0] = hit.bary[1] = hit.bary[2] = 0.0;
    hit.bary[k0] = 1.0 - t;
    hit.bary[k1] = t;
  };
  if (d1 <= 0.0 && d2 <= 0.0) return set_vertex(a, ap, 0);
  const double bp[3] = {p[0] - b[0], p[1] - b[1], p[2] - b[2]};
  const double d3 = dot3(ab, bp), d4 = dot3(ac, bp);
  if (d3 >= 0.0 && d4 <= d3) return set_vertex(b, bp, 1);
  const double vc = d1 * d4 - d3 * d2;
  if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {
    const double den = d1 - d3;
    const double t = den > 0.0 ? std::min(1.0, d1 / den) : 0.0;
    return set_edge(a, ap, ab, t, 0, 1);
  }
  const double cp[3] = {p[0] - c[0], p[1] - c[1], p[2] - c[2]};
  const double d5 = dot3(ab, cp), d6 = dot3(ac, cp);
  if (d6 >= 0.0 && d5 <= d6) return set_vertex(c, cp, 2);
  const double vb = d5 * d2 - d1 * d6;
  if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {
    const double den = d2 - d6;
    const double t = den > 0.0 ? std::min(1.0, d2 / den) : 0.0;
    return set_edge(a, ap, ac, t, 0, 2);
  }
  const double va = d3 * d6 - d5 * d4;
  if (va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0) {
    const double den = (d4 - d3) + (d5 - d6);
    const double t = den > 0.0 ? std::min(1.0, (d4 - d3) / den) : 0.0;
    const double bc[3] = {c[0] - b[0], c[1] - b[1], c[2] - b[2]};
    return set_edge(b, bp, bc, t, 1, 2);
  }
  const double den = va + vb + vc;
  if (!(den > 0.0) || va < 0.0 || vb < 0.0 || vc < 0.0) {
    // Only reachable through rounding on nearly flat triangles: the edges are exact.
    closest_on_edges(p, a, b, c, hit);
    return;
  }
  // Face region: project onto the plane.
  const double s = dot3(ap, n);
  hit.d2 = s * s;
  for (int i = 0; i < 3; ++i) hit.point[i] = p[i] - s * n[i];
  const double v = vb / den, w = vc / den;
  hit.bary[0] = std::max(0.0, 1.0 - v - w);
  hit.bary[1] = v;
  hit.bary[2] = w;
}

// Unit normal of a triangle, or zero when its area is negligible against its longest edge
// (|ab x ac| <= 1e-12 |e_max|^2, i.e. thinner than 1e-12 of its length).
inline void triangle_normal(const double* a, const double* b, const double* c, double* n) {
  const double ab[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  const double ac[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
  const double bc[3] = {c[0] - b[0], c[1] - b[1], c[2] - b[2]};
  double m[3];
  cross3(ab, ac, m);
  const double len = std::sqrt(dot3(m, m));
  const double emax = std::max(dot3(ab, ab), std::max(dot3(ac, ac), dot3(bc, bc)));
  if (!(len > 1e-12 * emax) || !std::isfinite(len)) {
    n[0] = n[1] = n[2] = 0.0;
    return;
  }
  n[0] = m[0] / len;
  n[1] = m[1] / len;
  n[2] = m[2] / len;
}

// Enclosing sphere of a triangle as in the seed: with (a, b) the longest edge, try the
// midpoint f; if c lies outside, move the centre along d = (u x v) x u, u = a - f, v = c - f,
// to the point equidistant from a, b and c. Degenerate triangles keep the midpoint and take the
// radius that covers all three corners.
inline void bounding_sphere(const double* p0, const double* p1, const double* p2,
                            double* centre, double& radius) {
  const double* pts[3] = {p0, p1, p2};
  auto dist2 = [](const double* x, const double* y) {
    const double d[3] = {x[0] - y[0], x[1] - y[1], x[2] - y[2]};
    return dot3(d, d);
  };
  const double e01 = dist2(p0, p1), e12 = dist2(p1, p2), e20 = dist2(p2, p0);
  int ia = 0, ib = 1, ic = 2;
  if (e12 >= e01 && e12 >= e20) {
    ia = 1; ib = 2; ic = 0;
  } else if (e20 >= e01 && e20 >= e12) {
    ia = 2; ib = 0; ic = 1;
  }
  const double* a = pts[ia];
  const double* b = pts[ib];
  const double* c = pts[ic];
  double f[3] = {(a[0] + b[0]) / 2, (a[1] + b[1]) / 2, (a[2] + b[2]) / 2};
  const double u[3] = {a[0] - f[0], a[1] - f[1], a[2] - f[2]};
  const double v[3] = {c[0] - f[0], c[1] - f[1], c[2] - f[2]};
  const double uu = dot3(u, u), vv = dot3(v, v);
  for (int i = 0; i < 3; ++i) centre[i] = f[i];
  if (vv > uu) {
    double uxv[3], d[3];
    cross3(u, v, uxv);
    cross3(uxv, u, d);
    const double dvu[3] = {v[0] - u[0], v[1] - u[1], v[2] - u[2]};
    const double den = 2.0 * dot3(d, dvu);
    if (den > 0.0) {
      const double gamma = (vv - uu) / den;
      if (gamma > 0.0)
        for (int i = 0; i < 3; ++i) centre[i] = f[i] + gamma * d[i];
    }
  }
  // Radius covering all corners (equals |q - a| in exact arithmetic; the max absorbs rounding
  // and degenerate cases) with a relative safety margin.
  const double r2 = std::max(dist2(centre, a), std::max(dist2(centre, b), dist2(centre, c)));
  radius = std::sqrt(r2) * (1.0 + 1e-12);
}

// Principal frame of a symmetric positive semi-definite 3x3 matrix (a covariance).
// On return, `vecs` rows are orthonormal, right-handed: row 0 is the eigenvector of the
// largest eigenvalue (closed-form eigenvalues, eigenvector from cross products of the rows of
// A - l1 I), rows 1 and 2 the eigenvectors of the 2x2 problem in the plane orthogonal to it.
// vals: the eigenvalues for the three rows. Degenerate cases fall back to valid frames.
inline void symmetric_eigen3(const double in[3][3], double vecs[3][3], double vals[3]) {
  const double a00 = in[0][0], a11 = in[1][1], a22 = in[2][2];
  const double a01 = in[0][1], a02 = in[0][2], a12 = in[1][2];
  const double scale = std::fabs(a00) + std::fabs(a11) + std::fabs(a22) + std::fabs(a01) +
                       std::fabs(a02) + std::fabs(a12);
  auto identity = [&]() {
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k) vecs[r][k] = (r == k) ? 1.0 : 0.0;
    vals[0] = a00; vals[1] = a11; vals[2] = a22;
  };
  if (!(scale > 0.0) || !std::isfinite(scale)) return identity();
  // Largest eigenvalue (trigonometric method for symmetric 3x3).
  const double p1 = a01 * a01 + a02 * a02 + a12 * a12;
  const double q = (a00 + a11 + a22) / 3.0;
  const double b00 = a00 - q, b11 = a11 - q, b22 = a22 - q;
  const double p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1;
  const double p = std::sqrt(p2 / 6.0);
  double l1 = q;
  if (p > 1e-300) {
    const double ip = 1.0 / p;
    const double c00 = b00 * ip, c11 = b11 * ip, c22 = b22 * ip;
    const double c01 = a01 * ip, c02 = a02 * ip, c12 = a12 * ip;
    const double det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) +
                       c02 * (c01 * c12 - c11 * c02);
    const double r = std::max(-1.0, std::min(1.0, det / 2.0));
    const double phi = std::acos(r) / 3.0;
    l1 = q + 2.0 * p * std::cos(phi);
  }
  // Eigenvector of l1: the largest cross product of two rows of (A - l1 I).
  const double r0[3] = {a00 - l1, a01, a02}, r1[3] = {a01, a11 - l1, a12},
               r2[3] = {a02, a12, a22 - l1};
  double x01[3], x02[3], x12[3];
  cross3(r0, r1, x01);
  cross3(r0, r2, x02);
  cross3(r1, r2, x12);
  const double n01 = dot3(x01, x01), n02 = dot3(x02, x02), n12 = dot3(x12, x12);
  double* best = x01;
  double nb = n01;
  if (n02 > nb) { best = x02; nb = n02; }
  if (n12 > nb) { best = x12; nb = n12; }
  double ex[3];
  if (nb > 1e-30 * scale * scale * scale * scale) {
    const double inv = 1.0 / std::sqrt(nb);
    for (int i = 0; i < 3; ++i) ex[i] = best[i] * inv;
  } else {
    // l1 has multiplicity >= 2 (isotropic or flat-circular): any vector of the largest
    // diagonal direction spans it well enough.
    const int k = (a00 >= a11 && a00 >= a22) ? 0 : (a11 >= a22 ? 1 : 2);
    ex[0] = ex[1] = ex[2] = 0.0;
    ex[k] = 1.0;
  }
  // Orthonormal basis (u, w) of the plane orthogonal to ex.
  double u[3];
  {
    const double t[3] = {std::fabs(ex[0]) < 0.6 ? 1.0 : 0.0,
                         std::fabs(ex[0]) < 0.6 ? 0.0 : 1.0, 0.0};
    double c[3];
    cross3(ex, t, c);
    const double inv = 1.0 / std::sqrt(dot3(c, c));
    for (int i = 0; i < 3; ++i) u[i] = c[i] * inv;
  }
  double w[3];
  cross3(ex, u, w);
  // 2x2 problem in (u, w).
  auto quad = [&](const double* x, const double* y) {
    const double Ay[3] = {a00 * y[0] + a01 * y[1] + a02 * y[2],
                          a01 * y[0] + a11 * y[1] + a12 * y[2],
                          a02 * y[0] + a12 * y[1] + a22 * y[2]};
    return dot3(x, Ay);
  };
  const double suu = quad(u, u), sww = quad(w, w), suw = quad(u, w);
  const double theta = 0.5 * std::atan2(2.0 * suw, suu - sww);
  const double cs = std::cos(theta), sn = std::sin(theta);
  double ey[3];
  for (int i = 0; i < 3; ++i) ey[i] = cs * u[i] + sn * w[i];
  double ez[3];
  cross3(ex, ey, ez);
  for (int i = 0; i < 3; ++i) {
    vecs[0][i] = ex[i];
    vecs[1][i] = ey[i];
    vecs[2][i] = ez[i];
  }
  vals[0] = l1;
  vals[1] = quad(ey, ey);
  vals[2] = quad(ez, ez);
}

}  // namespace spatial
