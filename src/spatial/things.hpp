// "Things" that the search structures bound: triangles of a mesh or points of a cloud.
// Each structure orders its things into slots (a flat, reordered array, so that the things of
// one leaf are adjacent in memory) and keeps the slot -> original index map and its inverse.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "geometry.hpp"
#include "parallel.hpp"

namespace spatial {

// Raw input for building: K vertices per thing (3 for triangles, 1 for points) in original
// order, and one sort point per thing (triangle centroid, or the point itself).
struct BuildInput {
  int64_t n = 0;
  int K = 3;
  std::vector<double> verts;  // n * K * 3
  std::vector<double> sort;   // n * 3
  const double* vert(int64_t i, int k) const { return &verts[(i * K + k) * 3]; }
  const double* sort_point(int64_t i) const { return &sort[i * 3]; }
};

#ifdef SPATIAL_STATS
inline thread_local int64_t g_thing_tests = 0, g_full_tests = 0, g_box_tests = 0;
#define SPATIAL_COUNT(x) (++(x))
#else
#define SPATIAL_COUNT(x) ((void)0)
#endif

struct Hit {
  double d2;
  int64_t slot;
};

struct Slots {
  std::vector<int32_t> ids;      // slot -> original index
  std::vector<int32_t> slot_of;  // original index -> slot
  void set(const std::vector<int64_t>& perm) {
    ids.assign(perm.begin(), perm.end());
    slot_of.assign(perm.size(), 0);
    for (size_t s = 0; s < perm.size(); ++s) slot_of[perm[s]] = static_cast<int32_t>(s);
  }
  size_t nbytes() const { return (ids.capacity() + slot_of.capacity()) * sizeof(int32_t); }
};

struct TriangleThings {
  static constexpr int K = 3;
  // a, b, c, unit normal (zero for degenerate), radius of the ball around the centroid
  // (a + b + c) / 3 that holds the corners
  static constexpr int STRIDE = 13;
  std::vector<double> data;
  Slots slots;

  // threads: as in parallel_for (0: all cores)
  void build(const BuildInput& in, const std::vector<int64_t>& perm, int threads = 1) {
    const int64_t n = static_cast<int64_t>(perm.size());
    data.resize(static_cast<size_t>(n) * STRIDE);
    parallel_for(n, threads, 16384, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s) {
        double* t = &data[s * STRIDE];
        for (int k = 0; k < 3; ++k)
          for (int i = 0; i < 3; ++i) t[3 * k + i] = in.vert(perm[s], k)[i];
        triangle_normal(t, t + 3, t + 6, t + 9);
        double g[3], r2 = 0.0;
        centroid(t, g);
        for (int k = 0; k < 3; ++k) {
          const double d[3] = {t[3 * k] - g[0], t[3 * k + 1] - g[1], t[3 * k + 2] - g[2]};
          r2 = std::max(r2, dot3(d, d));
        }
        t[12] = std::sqrt(r2) * (1.0 + 1e-9);
      }
    });
    slots.set(perm);
  }
  int64_t size() const { return static_cast<int64_t>(slots.ids.size()); }
  size_t nbytes() const { return data.capacity() * sizeof(double) + slots.nbytes(); }

  static inline void centroid(const double* t, double* g) {
    for (int i = 0; i < 3; ++i) g[i] = (t[i] + t[3 + i] + t[6 + i]) * (1.0 / 3.0);
  }

  // Updates `hit` when the thing in `slot` is strictly closer than hit.d2.
  inline void test(int64_t slot, const double* p, Hit& hit) const {
    SPATIAL_COUNT(g_thing_tests);
    const double* t = &data[slot * STRIDE];
    // The distance to the plane is a lower bound on the distance to the triangle.
    const double s = (p[0] - t[0]) * t[9] + (p[1] - t[1]) * t[10] + (p[2] - t[2]) * t[11];
    const double s2 = s * s;
    if (s2 >= hit.d2) return;
    // So is the one from the disc (centroid g, radius rho) in the plane that holds the triangle:
    // with s' the distance of p from the plane through g parallel to it, the in-plane offset of
    // p from the triangle is at least sqrt(|p - g|^2 - s'^2) - rho.
    {
      double g[3];
      centroid(t, g);
      const double dg[3] = {p[0] - g[0], p[1] - g[1], p[2] - g[2]};
      const double sg = dg[0] * t[9] + dg[1] * t[10] + dg[2] * t[11];
      const double q2 = dot3(dg, dg) - sg * sg;
      const double rho = t[12];
      if (q2 > rho * rho) {
        const double off = std::sqrt(q2) - rho;
        if (s2 + off * off >= hit.d2) return;
      }
    }
    SPATIAL_COUNT(g_full_tests);
    TriHit h;
    closest_on_triangle(p, t, t + 3, t + 6, t + 9, h);
    if (h.d2 < hit.d2) {
      hit.d2 = h.d2;
      hit.slot = slot;
    }
  }
  inline void exact(int64_t slot, const double* p, TriHit& h) const {
    const double* t = &data[slot * STRIDE];
    closest_on_triangle(p, t, t + 3, t + 6, t + 9, h);
  }
};

struct PointThings {
  static constexpr int K = 1;
  std::vector<double> data;  // 3 per slot
  Slots slots;

  void build(const BuildInput& in, const std::vector<int64_t>& perm, int = 1) {
    const int64_t n = static_cast<int64_t>(perm.size());
    data.resize(static_cast<size_t>(n) * 3);
    for (int64_t s = 0; s < n; ++s)
      for (int i = 0; i < 3; ++i) data[s * 3 + i] = in.vert(perm[s], 0)[i];
    slots.set(perm);
  }
  int64_t size() const { return static_cast<int64_t>(slots.ids.size()); }
  size_t nbytes() const { return data.capacity() * sizeof(double) + slots.nbytes(); }

  inline void test(int64_t slot, const double* p, Hit& hit) const {
    const double* x = &data[slot * 3];
    const double d[3] = {p[0] - x[0], p[1] - x[1], p[2] - x[2]};
    const double d2 = dot3(d, d);
    if (d2 < hit.d2) {
      hit.d2 = d2;
      hit.slot = slot;
    }
  }
  inline void exact(int64_t slot, const double* p, TriHit& h) const {
    const double* x = &data[slot * 3];
    const double d[3] = {p[0] - x[0], p[1] - x[1], p[2] - x[2]};
    h.d2 = dot3(d, d);
    for (int i = 0; i < 3; ++i) h.point[i] = x[i];
    h.bary[0] = 1.0;
    h.bary[1] = h.bary[2] = 0.0;
  }
};

}  // namespace spatial
