// The five search strategies of the seed over one interface:
//   LinearSearch (per-thing bounding-box filter), BoundingSphereSearch (per-thing enclosing
//   spheres), Octree, KDTree and CovarianceTree (principal-direction tree) of bounded things.
// Every strategy answers the same batched query (threaded through the shared pool of
// parallel.hpp, optional hinted start, optional maximum distance); see Index::query.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <numeric>
#include <stdexcept>
#include <string>
#include <vector>

#include "geometry.hpp"
#include "parallel.hpp"
#include "things.hpp"
#include "wide.hpp"

namespace spatial {

struct BuildOptions {
  int leaf_size = 8;       // a node with at most this many things is a leaf
  double min_diag = 0.0;   // ... or one whose box diagonal is at most this (0: off)
  int threads = 0;         // build threads (0: all cores)
};

// Per-query outputs (caller-owned buffers).
struct QueryOut {
  double* points;   // n * 3
  double* dist;     // n
  int64_t* ids;     // n
  double* bary;     // n * 3
};

struct Stats {
  int64_t n_nodes = 0;
  int depth = 0;
};

class Index {
 public:
  virtual ~Index() = default;
  // points: n * 3; hints: n original indices (-1: none) or nullptr; threads: 0 for all cores;
  // how: the shared thread pool, or new threads for this call (the benchmark's peer).
  virtual void query(const double* points, int64_t n, const int64_t* hints, double max_distance,
                     int threads, Threading how, QueryOut out) const = 0;
  virtual int64_t size() const = 0;
  virtual size_t nbytes() const = 0;
  virtual Stats stats() const = 0;
};

constexpr int STACK_SIZE = 512;
constexpr int MAX_SPLIT_DEPTH = 48;  // beyond this, splits fall back to balanced medians

// Spread the low 10 bits of x so that two zero bits separate consecutive bits.
inline uint32_t spread_bits10(uint32_t x) {
  x &= 0x3ff;
  x = (x | x << 16) & 0x030000ffu;
  x = (x | x << 8) & 0x0300f00fu;
  x = (x | x << 4) & 0x030c30c3u;
  x = (x | x << 2) & 0x09249249u;
  return x;
}

// Permutation of the points sorting them along a Morton (Z-order) curve over their bounding
// box (a 1024^3 grid; stable LSD radix sort of the 30-bit codes, O(n)); empty for small
// batches (not worth it).
inline std::vector<int64_t> morton_order(const double* p, int64_t n) {
  std::vector<int64_t> order;
  if (n < 512) return order;
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (int64_t i = 0; i < n; ++i)
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], p[3 * i + k]);
      hi[k] = std::max(hi[k], p[3 * i + k]);
    }
  double scale[3];
  for (int k = 0; k < 3; ++k) scale[k] = hi[k] > lo[k] ? 1023.999 / (hi[k] - lo[k]) : 0.0;
  std::vector<uint32_t> code(n), code2(n);
  std::vector<int64_t> tmp(n);
  order.resize(n);
  for (int64_t i = 0; i < n; ++i) {
    uint32_t c = 0;
    for (int k = 0; k < 3; ++k) {
      const double x = std::min(1023.0, std::max(0.0, (p[3 * i + k] - lo[k]) * scale[k]));
      c |= spread_bits10(static_cast<uint32_t>(x)) << k;
    }
    code[i] = c;
    order[i] = i;
  }
  // three passes of 10 bits, least significant first (stable)
  for (int shift = 0; shift < 30; shift += 10) {
    std::vector<int64_t> count(1025, 0);
    for (int64_t i = 0; i < n; ++i) ++count[((code[i] >> shift) & 1023u) + 1];
    for (int b = 0; b < 1024; ++b) count[b + 1] += count[b];
    for (int64_t i = 0; i < n; ++i) {
      const int64_t dst = count[(code[i] >> shift) & 1023u]++;
      code2[dst] = code[i];
      tmp[dst] = order[i];
    }
    code.swap(code2);
    order.swap(tmp);
  }
  return order;
}

// Batched query loop shared by all strategies; Derived provides
//   void search(const double* p, Hit& hit) const  (improves hit; hit.d2 is the bound)
//   void search_from(const double* p, Hit& hit) const  (same, hit.slot >= 0 is a seed)
//   Things things_  (the slot storage: test / exact / slots)
template <class Derived, class Things>
class IndexImpl : public Index {
 public:
  void query(const double* points, int64_t n, const int64_t* hints, double max_distance,
             int threads, Threading how, QueryOut out) const override {
    const Derived& self = static_cast<const Derived&>(*this);
    const Things& th = self.things_;
    const double max_d2 = max_distance * max_distance;
    // Accept distances equal to max_distance: start just above its square.
    const double init_d2 =
        std::isinf(max_d2) ? INFINITY : std::nextafter(max_d2, INFINITY);
    // Process the queries in Morton order of their positions: consecutive queries then walk
    // the same nodes (cache-hot), and each query is seeded with the answer of the previous one
    // (one extra thing test; the answer is unchanged, the initial bound is tighter).
    std::vector<int64_t> order = morton_order(points, n);
    parallel_for(n, threads, 1024, [&](int64_t begin, int64_t end) {
      int64_t prev_slot = -1;
      for (int64_t j = begin; j < end; ++j) {
        const int64_t i = order.empty() ? j : order[j];
        const double* p = points + 3 * i;
        Hit hit{init_d2, -1};
        if (hints != nullptr && hints[i] >= 0) {
          const int64_t slot = th.slots.slot_of[hints[i]];
          TriHit h;
          th.exact(slot, p, h);
          if (h.d2 < hit.d2) hit = Hit{h.d2, slot};
        }
        if (hit.slot >= 0) {
          // a hint: search bottom-up from its leaf (where the strategy supports it)
          if (prev_slot >= 0 && prev_slot != hit.slot) th.test(prev_slot, p, hit);
          self.search_from(p, hit);
        } else {
          // no hint: the previous (Morton-adjacent) answer only tightens the initial bound
          // (a bottom-up search from its leaf was tried: fewer box tests, more triangle
          // tests, slower on the tube)
          if (prev_slot >= 0) th.test(prev_slot, p, hit);
          self.search(p, hit);
        }
        TriHit h;
        bool found = hit.slot >= 0;
        if (found) {
          th.exact(hit.slot, p, h);
          found = h.d2 <= max_d2;
          prev_slot = hit.slot;
        }
        if (found) {
          for (int k = 0; k < 3; ++k) {
            out.points[3 * i + k] = h.point[k];
            out.bary[3 * i + k] = h.bary[k];
          }
          out.dist[i] = std::sqrt(h.d2);
          out.ids[i] = th.slots.ids[hit.slot];
        } else {
          for (int k = 0; k < 3; ++k) {
            out.points[3 * i + k] = NAN;
            out.bary[3 * i + k] = NAN;
          }
          out.dist[i] = INFINITY;
          out.ids[i] = -1;
        }
      }
    }, how);
  }
  int64_t size() const override { return static_cast<const Derived&>(*this).things_.size(); }
};

// ---------------------------------------------------------------------------------------------
// Linear search with the seed's per-thing bounding-box filter.
template <class Things>
class LinearSearch : public IndexImpl<LinearSearch<Things>, Things> {
 public:
  Things things_;
  std::vector<double> boxes_;  // 6 per slot: lower, upper

  LinearSearch(const BuildInput& in, const BuildOptions&) {
    std::vector<int64_t> perm(in.n);
    std::iota(perm.begin(), perm.end(), int64_t(0));
    things_.build(in, perm);
    boxes_.resize(6 * in.n);
    for (int64_t s = 0; s < in.n; ++s) {
      double* b = &boxes_[6 * s];
      for (int i = 0; i < 3; ++i) {
        b[i] = INFINITY;
        b[3 + i] = -INFINITY;
      }
      for (int k = 0; k < in.K; ++k)
        for (int i = 0; i < 3; ++i) {
          b[i] = std::min(b[i], in.vert(s, k)[i]);
          b[3 + i] = std::max(b[3 + i], in.vert(s, k)[i]);
        }
    }
  }
  void search(const double* p, Hit& hit) const {
    double bound = std::sqrt(hit.d2);
    const int64_t n = things_.size();
    for (int64_t s = 0; s < n; ++s) {
      const double* b = &boxes_[6 * s];
      if (b[0] - bound <= p[0] && p[0] <= b[3] + bound && b[1] - bound <= p[1] &&
          p[1] <= b[4] + bound && b[2] - bound <= p[2] && p[2] <= b[5] + bound) {
        const double before = hit.d2;
        things_.test(s, p, hit);
        if (hit.d2 < before) bound = std::sqrt(hit.d2);
      }
    }
  }
  void search_from(const double* p, Hit& hit) const { search(p, hit); }
  size_t nbytes() const override { return things_.nbytes() + boxes_.capacity() * sizeof(double); }
  Stats stats() const override { return Stats{0, 0}; }
};

// ---------------------------------------------------------------------------------------------
// Linear search with the seed's per-thing enclosing spheres.
template <class Things>
class BoundingSphereSearch : public IndexImpl<BoundingSphereSearch<Things>, Things> {
 public:
  Things things_;
  std::vector<double> spheres_;  // 4 per slot: centre, radius

  BoundingSphereSearch(const BuildInput& in, const BuildOptions&) {
    std::vector<int64_t> perm(in.n);
    std::iota(perm.begin(), perm.end(), int64_t(0));
    things_.build(in, perm);
    spheres_.resize(4 * in.n);
    for (int64_t s = 0; s < in.n; ++s) {
      double* q = &spheres_[4 * s];
      if (in.K == 3) {
        bounding_sphere(in.vert(s, 0), in.vert(s, 1), in.vert(s, 2), q, q[3]);
      } else {
        for (int i = 0; i < 3; ++i) q[i] = in.vert(s, 0)[i];
        q[3] = 0.0;
      }
    }
  }
  void search(const double* p, Hit& hit) const {
    double bound = std::sqrt(hit.d2);
    const int64_t n = things_.size();
    for (int64_t s = 0; s < n; ++s) {
      const double* q = &spheres_[4 * s];
      const double d[3] = {p[0] - q[0], p[1] - q[1], p[2] - q[2]};
      const double reach = bound + q[3];  // |p - q| - rho <= bound
      if (dot3(d, d) <= reach * reach) {
        const double before = hit.d2;
        things_.test(s, p, hit);
        if (hit.d2 < before) bound = std::sqrt(hit.d2);
      }
    }
  }
  void search_from(const double* p, Hit& hit) const { search(p, hit); }
  size_t nbytes() const override {
    return things_.nbytes() + spheres_.capacity() * sizeof(double);
  }
  Stats stats() const override { return Stats{0, 0}; }
};

// ---------------------------------------------------------------------------------------------
// Axis-aligned boxes (Octree, KDTree).
struct AabbNode {
  double lo[3], hi[3];
  int32_t child;   // first child (children are contiguous), -1 for a leaf
  int32_t nchild;  // number of children
  int32_t first;   // leaf: first slot
  int32_t count;   // leaf: number of slots
  inline double dist2(const double* p) const {
    SPATIAL_COUNT(g_box_tests);
    double s = 0.0;
    for (int i = 0; i < 3; ++i) {
      const double e = std::max(std::max(lo[i] - p[i], p[i] - hi[i]), 0.0);
      s += e * e;
    }
    return s;
  }
};

// Oriented boxes (CovarianceTree): rows of R are the node's local axes in world coordinates,
// the box is centre c (world) +- half-extents h along those axes.
struct ObbNode {
  double R[9];
  double c[3];
  double h[3];
  int32_t child;  // first of two adjacent children, -1 for a leaf
  int32_t first;
  int32_t count;
  int32_t pad;
  inline double dist2(const double* p) const {
    SPATIAL_COUNT(g_box_tests);
    const double d0 = p[0] - c[0], d1 = p[1] - c[1], d2 = p[2] - c[2];
    const double l0 = R[0] * d0 + R[1] * d1 + R[2] * d2;
    const double l1 = R[3] * d0 + R[4] * d1 + R[5] * d2;
    const double l2 = R[6] * d0 + R[7] * d1 + R[8] * d2;
    const double e0 = std::max(std::fabs(l0) - h[0], 0.0);
    const double e1 = std::max(std::fabs(l1) - h[1], 0.0);
    const double e2 = std::max(std::fabs(l2) - h[2], 0.0);
    return e0 * e0 + e1 * e1 + e2 * e2;
  }
};

struct StackEntry {
  int32_t node;
  double d2;
};

// Depth-first search of a binary tree, nearer child first; a node is pruned when the distance
// from the query to its box (i.e. the box enlarged by the current bound) is not below the bound.
template <class Node, class Things>
inline void search_binary(const std::vector<Node>& nodes, const Things& things, const double* p,
                          Hit& hit, int32_t node = 0) {
  StackEntry stack[STACK_SIZE];
  int sp = 0;
  if (nodes.empty() || !(nodes[node].dist2(p) < hit.d2)) return;
  for (;;) {
    const Node& nd = nodes[node];
    if (nd.child < 0) {
      const int64_t end = int64_t(nd.first) + nd.count;
      for (int64_t s = nd.first; s < end; ++s) things.test(s, p, hit);
    } else {
      int32_t n0 = nd.child, n1 = nd.child + 1;
      double d0 = nodes[n0].dist2(p), d1 = nodes[n1].dist2(p);
      if (d1 < d0) {
        std::swap(d0, d1);
        std::swap(n0, n1);
      }
      if (d0 < hit.d2) {
        if (d1 < hit.d2) stack[sp++] = StackEntry{n1, d1};
        node = n0;
        continue;
      }
    }
    bool next = false;
    while (sp > 0) {
      const StackEntry e = stack[--sp];
      if (e.d2 < hit.d2) {
        node = e.node;
        next = true;
        break;
      }
    }
    if (!next) return;
  }
}

// Parent of every node and leaf of every slot of a binary tree (for bottom-up searches).
template <class Node>
void link_binary(const std::vector<Node>& nodes, int64_t n_slots, std::vector<int32_t>& parent,
                 std::vector<int32_t>& leaf_of) {
  parent.assign(nodes.size(), -1);
  leaf_of.assign(n_slots, 0);
  for (size_t i = 0; i < nodes.size(); ++i) {
    const Node& nd = nodes[i];
    if (nd.child >= 0) {
      parent[nd.child] = parent[nd.child + 1] = static_cast<int32_t>(i);
    } else {
      for (int64_t s = nd.first; s < int64_t(nd.first) + nd.count; ++s)
        leaf_of[s] = static_cast<int32_t>(i);
    }
  }
}

// Bottom-up search from the leaf of the seed hit.slot: that leaf first, then the sibling of
// every node on the way up to the root (each sibling subtree searched top-down). Every other
// thing lies in exactly one of those siblings, so the answer equals the top-down search; with
// a good seed most siblings are pruned by a single box test.
template <class Node, class Things>
inline void search_binary_from(const std::vector<Node>& nodes, const std::vector<int32_t>& parent,
                               const std::vector<int32_t>& leaf_of, const Things& things,
                               const double* p, Hit& hit) {
  int32_t node = leaf_of[hit.slot];
  {
    const Node& nd = nodes[node];
    const int64_t end = int64_t(nd.first) + nd.count;
    for (int64_t s = nd.first; s < end; ++s) things.test(s, p, hit);
  }
  while (node != 0) {
    const int32_t par = parent[node];
    const int32_t sib = (nodes[par].child == node) ? node + 1 : node - 1;
    search_binary(nodes, things, p, hit, sib);
    node = par;
  }
}

// Depth-first search of an n-ary tree (octree), children in order of box distance.
template <class Things>
inline void search_nary(const std::vector<AabbNode>& nodes, const Things& things,
                        const double* p, Hit& hit) {
  StackEntry stack[STACK_SIZE];
  int sp = 0;
  if (nodes.empty() || !(nodes[0].dist2(p) < hit.d2)) return;
  stack[sp++] = StackEntry{0, 0.0};
  while (sp > 0) {
    const StackEntry e = stack[--sp];
    if (!(e.d2 < hit.d2)) continue;
    const AabbNode& nd = nodes[e.node];
    if (nd.child < 0) {
      const int64_t end = int64_t(nd.first) + nd.count;
      for (int64_t s = nd.first; s < end; ++s) things.test(s, p, hit);
      continue;
    }
    StackEntry kids[8];
    int nk = 0;
    for (int c = 0; c < nd.nchild; ++c) {
      const double d = nodes[nd.child + c].dist2(p);
      if (d < hit.d2) {
        // insertion sort, farthest first (so the nearest is popped first)
        int j = nk++;
        while (j > 0 && kids[j - 1].d2 < d) {
          kids[j] = kids[j - 1];
          --j;
        }
        kids[j] = StackEntry{nd.child + c, d};
      }
    }
    for (int j = 0; j < nk; ++j) stack[sp++] = kids[j];
  }
}

inline void aabb_of(const BuildInput& in, const int64_t* ids, int64_t count, double* lo,
                    double* hi) {
  for (int i = 0; i < 3; ++i) {
    lo[i] = INFINITY;
    hi[i] = -INFINITY;
  }
  for (int64_t j = 0; j < count; ++j)
    for (int k = 0; k < in.K; ++k) {
      const double* v = in.vert(ids[j], k);
      for (int i = 0; i < 3; ++i) {
        lo[i] = std::min(lo[i], v[i]);
        hi[i] = std::max(hi[i], v[i]);
      }
    }
}

inline int longest_axis(const double* lo, const double* hi) {
  const double e0 = hi[0] - lo[0], e1 = hi[1] - lo[1], e2 = hi[2] - lo[2];
  return (e0 >= e1 && e0 >= e2) ? 0 : (e1 >= e2 ? 1 : 2);
}

inline bool is_leaf(int64_t count, double diag, const BuildOptions& opt) {
  return count <= opt.leaf_size || (opt.min_diag > 0.0 && diag <= opt.min_diag);
}

// Median split of ids[0, count) by the sort-point coordinate along `axis`; returns the split.
inline int64_t median_split(const BuildInput& in, int64_t* ids, int64_t count, int axis) {
  const int64_t mid = count / 2;
  std::nth_element(ids, ids + mid, ids + count, [&](int64_t a, int64_t b) {
    return in.sort_point(a)[axis] < in.sort_point(b)[axis];
  });
  return mid;
}

// ---------------------------------------------------------------------------------------------
// Octree of bounded things: split at the centre of the node's box into up to eight octants by
// the things' sort points (empty octants are dropped).
template <class Things>
class Octree : public IndexImpl<Octree<Things>, Things> {
 public:
  Things things_;
  std::vector<AabbNode> nodes_;
  int depth_ = 0;

  Octree(const BuildInput& in, const BuildOptions& opt) {
    std::vector<int64_t> perm(in.n);
    std::iota(perm.begin(), perm.end(), int64_t(0));
    nodes_.emplace_back();
    std::vector<int64_t> tmp(in.n);
    build(in, opt, perm, tmp, 0, in.n, 0, 0);
    nodes_.shrink_to_fit();
    things_.build(in, perm);
  }

  void build(const BuildInput& in, const BuildOptions& opt, std::vector<int64_t>& perm,
             std::vector<int64_t>& tmp, int64_t lo, int64_t hi, int depth, int32_t idx) {
    depth_ = std::max(depth_, depth);
    const int64_t count = hi - lo;
    double blo[3], bhi[3];
    aabb_of(in, &perm[lo], count, blo, bhi);
    {
      AabbNode& nd = nodes_[idx];
      for (int i = 0; i < 3; ++i) {
        nd.lo[i] = blo[i];
        nd.hi[i] = bhi[i];
      }
      nd.child = -1;
      nd.nchild = 0;
      nd.first = static_cast<int32_t>(lo);
      nd.count = static_cast<int32_t>(count);
    }
    const double dd[3] = {bhi[0] - blo[0], bhi[1] - blo[1], bhi[2] - blo[2]};
    if (is_leaf(count, std::sqrt(dot3(dd, dd)), opt)) return;
    // Octant partition (counting sort by octant code).
    int64_t bounds[9] = {0};
    int n_nonempty = 0;
    if (depth < MAX_SPLIT_DEPTH / 2) {
      const double ctr[3] = {(blo[0] + bhi[0]) / 2, (blo[1] + bhi[1]) / 2, (blo[2] + bhi[2]) / 2};
      int64_t cnt[8] = {0};
      auto code = [&](int64_t id) {
        const double* s = in.sort_point(id);
        return (s[0] >= ctr[0] ? 4 : 0) | (s[1] >= ctr[1] ? 2 : 0) | (s[2] >= ctr[2] ? 1 : 0);
      };
      for (int64_t j = lo; j < hi; ++j) cnt[code(perm[j])]++;
      for (int c = 0; c < 8; ++c) {
        bounds[c + 1] = bounds[c] + cnt[c];
        n_nonempty += cnt[c] > 0;
      }
      if (n_nonempty >= 2) {
        int64_t pos[8];
        for (int c = 0; c < 8; ++c) pos[c] = bounds[c];
        for (int64_t j = lo; j < hi; ++j) tmp[lo + pos[code(perm[j])]++] = perm[j];
        std::copy(tmp.begin() + lo, tmp.begin() + hi, perm.begin() + lo);
      }
    }
    std::vector<std::pair<int64_t, int64_t>> parts;
    if (n_nonempty >= 2) {
      for (int c = 0; c < 8; ++c)
        if (bounds[c + 1] > bounds[c]) parts.emplace_back(lo + bounds[c], lo + bounds[c + 1]);
    } else {  // all sort points in one octant (or too deep): balanced median split
      const int64_t mid = lo + median_split(in, &perm[lo], count, longest_axis(blo, bhi));
      parts.emplace_back(lo, mid);
      parts.emplace_back(mid, hi);
    }
    const int32_t child = static_cast<int32_t>(nodes_.size());
    nodes_.resize(nodes_.size() + parts.size());
    nodes_[idx].child = child;
    nodes_[idx].nchild = static_cast<int32_t>(parts.size());
    for (size_t c = 0; c < parts.size(); ++c)
      build(in, opt, perm, tmp, parts[c].first, parts[c].second, depth + 1,
            child + static_cast<int32_t>(c));
  }

  void search(const double* p, Hit& hit) const { search_nary(nodes_, things_, p, hit); }
  void search_from(const double* p, Hit& hit) const { search(p, hit); }
  size_t nbytes() const override {
    return things_.nbytes() + nodes_.capacity() * sizeof(AabbNode);
  }
  Stats stats() const override { return Stats{static_cast<int64_t>(nodes_.size()), depth_}; }
};

// ---------------------------------------------------------------------------------------------
// Binary trees built top-down; the first levels are built in parallel into separate node
// arrays that are spliced afterwards (children of a node stay adjacent).

// Builds the two children of a node, whose slots out[child], out[child + 1] exist: the left
// subtree by left(out, child) on this thread, the right one by right(array, 0) into a separate
// array, possibly on a pool worker, then spliced in (right[0] -> out[child + 1],
// right[k >= 1] -> out[base + k - 1], base the end of the left subtree's nodes). The nodes
// and their order are those of a serial build of the left subtree followed by the right one.
// Returns the larger of the two subtrees' depths.
template <class Node, class Left, class Right>
int build_children_in_parallel(std::vector<Node>& out, int32_t child, Left&& left,
                               Right&& right) {
  std::vector<Node> right_nodes(1);
  int dl = 0, dr = 0;
  fork_join([&]() { dl = left(out, child); }, [&]() { dr = right(right_nodes, 0); });
  const int32_t base = static_cast<int32_t>(out.size());
  out.resize(out.size() + right_nodes.size() - 1);
  auto remap = [&](int32_t k) { return k == 0 ? child + 1 : base + k - 1; };
  for (size_t k = 0; k < right_nodes.size(); ++k) {
    Node nd = right_nodes[k];
    if (nd.child >= 0) nd.child = remap(nd.child);
    out[remap(static_cast<int32_t>(k))] = nd;
  }
  return std::max(dl, dr);
}

template <class Node, class Splitter>
struct BinaryBuilder {
  const BuildInput& in;
  const BuildOptions& opt;
  Splitter& split;  // bool make(Node&, ids, count, depth) -> leaf?; int64 partition(...)
  std::vector<int64_t>& perm;

  // Builds the subtree of perm[lo, hi) into out[idx]; returns its depth.
  int build(std::vector<Node>& out, int32_t idx, int64_t lo, int64_t hi, int depth,
            int par_levels) {
    Node node;
    const bool leaf = split.make(node, &perm[lo], hi - lo, depth);
    node.child = -1;
    node.first = static_cast<int32_t>(lo);
    node.count = static_cast<int32_t>(hi - lo);
    out[idx] = node;
    if (leaf) return depth;
    int64_t mid = lo + split.partition(node, &perm[lo], hi - lo, depth);
    if (mid <= lo || mid >= hi) mid = lo + (hi - lo) / 2;  // degenerate split: halve
    const int32_t child = static_cast<int32_t>(out.size());
    out.resize(out.size() + 2);
    out[idx].child = child;
    if (par_levels > 0 && hi - lo > 20000) {
      return build_children_in_parallel(
          out, child,
          [&](std::vector<Node>& o, int32_t i) {
            return build(o, i, lo, mid, depth + 1, par_levels - 1);
          },
          [&](std::vector<Node>& o, int32_t i) {
            return build(o, i, mid, hi, depth + 1, par_levels - 1);
          });
    }
    const int dl = build(out, child, lo, mid, depth + 1, par_levels);
    const int dr = build(out, child + 1, mid, hi, depth + 1, par_levels);
    return std::max(dl, dr);
  }
};

inline int parallel_levels(int threads) {
  if (threads <= 0) threads = default_threads();
  threads = std::min(threads, 64);
  int levels = 0;
  while ((1 << levels) < threads) ++levels;
  return levels;
}

// KD tree of bounded things: axis-aligned node boxes over all vertices, split along the
// longest box axis at the median sort point.
template <class Things>
class KDTree : public IndexImpl<KDTree<Things>, Things> {
 public:
  Things things_;
  std::vector<AabbNode> nodes_;
  int depth_ = 0;

  struct Split {
    const BuildInput& in;
    const BuildOptions& opt;
    bool make(AabbNode& nd, const int64_t* ids, int64_t count, int) {
      aabb_of(in, ids, count, nd.lo, nd.hi);
      nd.nchild = 2;
      const double dd[3] = {nd.hi[0] - nd.lo[0], nd.hi[1] - nd.lo[1], nd.hi[2] - nd.lo[2]};
      return is_leaf(count, std::sqrt(dot3(dd, dd)), opt);
    }
    int64_t partition(const AabbNode& nd, int64_t* ids, int64_t count, int) {
      return median_split(in, ids, count, longest_axis(nd.lo, nd.hi));
    }
  };

  KDTree(const BuildInput& in, const BuildOptions& opt) {
    std::vector<int64_t> perm(in.n);
    std::iota(perm.begin(), perm.end(), int64_t(0));
    Split split{in, opt};
    BinaryBuilder<AabbNode, Split> b{in, opt, split, perm};
    nodes_.resize(1);
    depth_ = b.build(nodes_, 0, 0, in.n, 0, parallel_levels(opt.threads));
    nodes_.shrink_to_fit();
    things_.build(in, perm);
    link_binary(nodes_, in.n, parent_, leaf_of_);
  }
  std::vector<int32_t> parent_, leaf_of_;
  void search(const double* p, Hit& hit) const { search_binary(nodes_, things_, p, hit); }
  void search_from(const double* p, Hit& hit) const {
    search_binary_from(nodes_, parent_, leaf_of_, things_, p, hit);
  }
  size_t nbytes() const override {
    return things_.nbytes() + nodes_.capacity() * sizeof(AabbNode) +
           (parent_.capacity() + leaf_of_.capacity()) * sizeof(int32_t);
  }
  Stats stats() const override { return Stats{static_cast<int64_t>(nodes_.size()), depth_}; }
};

// ---------------------------------------------------------------------------------------------
// Covariance (principal-direction) tree: each node has its own frame (origin at the centroid of
// its things' vertices, x along the largest eigenvector of their covariance), an oriented box
// in that frame over all vertices, and splits by the sign of the local x of the sort points.
template <class Things>
class CovarianceTree : public IndexImpl<CovarianceTree<Things>, Things> {
 public:
  Things things_;
  std::vector<ObbNode> nodes_;  // the binary tree (build only)
  WideTree wide_;
  int64_t n_nodes_ = 0;
  int depth_ = 0;

  CovarianceTree(const BuildInput& in, const BuildOptions& opt) : in_(in), opt_(opt), K_(in.K) {
    const int64_t nv = in.n * in.K;
    for (int64_t j = 0; j < nv; ++j)
      for (int i = 0; i < 3; ++i) g_[i] += in.verts[3 * j + i];
    for (int i = 0; i < 3; ++i) g_[i] /= static_cast<double>(std::max<int64_t>(nv, 1));
    // Records (the things' vertices relative to g, for accuracy far from the origin) are
    // partitioned in place with the permutation, so every pass reads memory sequentially.
    recs_.resize(static_cast<size_t>(nv) * 3);
    parallel_for(nv, opt.threads, 65536, [&](int64_t begin, int64_t end) {
      for (int64_t j = begin; j < end; ++j)
        for (int i = 0; i < 3; ++i) recs_[3 * j + i] = in.verts[3 * j + i] - g_[i];
    });
    perm_.resize(in.n);
    std::iota(perm_.begin(), perm_.end(), int64_t(0));
    keys_.resize(in.n);
    double m[9];
    moments_of(0, in.n, m);
    nodes_.resize(1);
    depth_ = build(nodes_, 0, 0, in.n, 0, parallel_levels(opt.threads), m);
    nodes_.shrink_to_fit();
    std::vector<double>().swap(recs_);
    std::vector<double>().swap(keys_);
    things_.build(in, perm_, opt.threads);
    std::vector<int64_t>().swap(perm_);
    // searches run on the 4-wide float layout of the tree (wide.hpp); the binary nodes go
    wide_.build(nodes_, in.n, g_);
    n_nodes_ = static_cast<int64_t>(nodes_.size());
    std::vector<ObbNode>().swap(nodes_);
  }
  void search(const double* p, Hit& hit) const { wide_.search(things_, p, hit); }
  void search_from(const double* p, Hit& hit) const { wide_.search_from(things_, p, hit); }
  size_t nbytes() const override { return things_.nbytes() + wide_.nbytes(); }
  Stats stats() const override { return Stats{n_nodes_, depth_}; }

 private:
  const BuildInput& in_;
  BuildOptions opt_;
  int K_;
  double g_[3] = {0, 0, 0};
  std::vector<double> recs_;   // K * 3 per thing, in the order of perm_
  std::vector<int64_t> perm_;  // slot -> original index

  double* rec(int64_t j) { return &recs_[static_cast<size_t>(j) * K_ * 3]; }
  void swap_things(int64_t a, int64_t b) {
    std::swap(perm_[a], perm_[b]);
    double* x = rec(a);
    double* y = rec(b);
    for (int k = 0; k < 3 * K_; ++k) std::swap(x[k], y[k]);
  }

  std::vector<double> keys_;  // local x of the sort point of each thing, in the order of perm_

  static void add_moments(double* m, const double* r) {
    m[0] += r[0]; m[1] += r[1]; m[2] += r[2];
    m[3] += r[0] * r[0]; m[4] += r[0] * r[1]; m[5] += r[0] * r[2];
    m[6] += r[1] * r[1]; m[7] += r[1] * r[2]; m[8] += r[2] * r[2];
  }

  // Fills `nd` for things [lo, hi) and returns whether it is a leaf. `m`: the moments (sum,
  // sum of outer products of the vertices relative to g) of the range. For an inner node the
  // same pass stores the split keys (local x of each sort point, the centroid of the thing's
  // vertices) and the moments of the two sides of the sign split (mneg: key < 0).
  bool make(ObbNode& nd, int64_t lo, int64_t hi, const double* m, double* mneg, double* mpos) {
    const int64_t nv = (hi - lo) * K_;
    const double npts = static_cast<double>(nv);
    double origin[3];
    for (int i = 0; i < 3; ++i) origin[i] = m[i] / npts;
    double C[3][3];
    const int idx[3][3] = {{3, 4, 5}, {4, 6, 7}, {5, 7, 8}};
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) C[a][b] = m[idx[a][b]] / npts - origin[a] * origin[b];
    double vecs[3][3], vals[3];
    symmetric_eigen3(C, vecs, vals);
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) nd.R[3 * a + b] = vecs[a][b];
    const double* R = nd.R;
    const bool may_split = (hi - lo) > opt_.leaf_size;
    for (int k = 0; k < 9; ++k) mneg[k] = mpos[k] = 0.0;
    // Oriented box over all vertices in the node frame (+ keys and side moments).
    double blo[3] = {INFINITY, INFINITY, INFINITY}, bhi[3] = {-INFINITY, -INFINITY, -INFINITY};
    const double inv_k = 1.0 / K_;
    for (int64_t t = lo; t < hi; ++t) {
      const double* r = rec(t);
      double kx = 0.0;
      for (int k = 0; k < K_; ++k, r += 3) {
        const double d0 = r[0] - origin[0], d1 = r[1] - origin[1], d2 = r[2] - origin[2];
        const double l0 = R[0] * d0 + R[1] * d1 + R[2] * d2;
        const double l1 = R[3] * d0 + R[4] * d1 + R[5] * d2;
        const double l2 = R[6] * d0 + R[7] * d1 + R[8] * d2;
        blo[0] = std::min(blo[0], l0); bhi[0] = std::max(bhi[0], l0);
        blo[1] = std::min(blo[1], l1); bhi[1] = std::max(bhi[1], l1);
        blo[2] = std::min(blo[2], l2); bhi[2] = std::max(bhi[2], l2);
        kx += l0;
      }
      if (may_split) {
        kx *= inv_k;  // local x of the centroid (the frame is affine)
        keys_[t] = kx;
        if (kx < 0.0) {
          r = rec(t);
          for (int k = 0; k < K_; ++k, r += 3) add_moments(mneg, r);
        }
      }
    }
    // The other side's moments by difference (they only steer the children's frames; the
    // boxes are computed from the vertices, so rounding here cannot affect correctness).
    if (may_split)
      for (int k = 0; k < 9; ++k) mpos[k] = m[k] - mneg[k];
    double mid[3], diag2 = 0.0;
    for (int a = 0; a < 3; ++a) {
      mid[a] = (blo[a] + bhi[a]) / 2;
      // Half extent with a margin for the rounding of the transforms (relative to the
      // coordinates' magnitude, which g and the node origin keep small).
      nd.h[a] = (bhi[a] - blo[a]) / 2 +
                1e-12 * (std::fabs(blo[a]) + std::fabs(bhi[a]) + std::fabs(g_[a]) +
                         std::fabs(origin[a]));
      diag2 += (bhi[a] - blo[a]) * (bhi[a] - blo[a]);
    }
    for (int i = 0; i < 3; ++i)
      nd.c[i] = g_[i] + origin[i] + R[i] * mid[0] + R[3 + i] * mid[1] + R[6 + i] * mid[2];
    nd.pad = 0;
    return !may_split || is_leaf(hi - lo, std::sqrt(diag2), opt_);
  }

  void moments_of(int64_t lo, int64_t hi, double* m) {
    for (int k = 0; k < 9; ++k) m[k] = 0.0;
    const double* r = rec(lo);
    for (int64_t j = 0; j < (hi - lo) * K_; ++j, r += 3) add_moments(m, r);
  }

  void swap_all(int64_t a, int64_t b) {
    swap_things(a, b);
    std::swap(keys_[a], keys_[b]);
  }

  // Split by the sign of the keys (local x of the sort points); a balanced median split when
  // one side would be empty or the tree is too deep (then `sign_split` is false).
  int64_t partition(int64_t lo, int64_t hi, int depth, bool& sign_split) {
    sign_split = false;
    if (depth < MAX_SPLIT_DEPTH) {
      int64_t i = lo, j = hi - 1;
      for (;;) {
        while (i <= j && keys_[i] < 0.0) ++i;
        while (i <= j && !(keys_[j] < 0.0)) --j;
        if (i >= j) break;
        swap_all(i, j);
        ++i;
        --j;
      }
      if (i > lo && i < hi) {
        sign_split = true;
        return i;
      }
    }
    const int64_t n = hi - lo, mid = n / 2;
    std::vector<std::pair<double, int64_t>> key(n);
    for (int64_t j = 0; j < n; ++j) key[j] = {keys_[lo + j], lo + j};
    std::nth_element(key.begin(), key.begin() + mid, key.end());
    std::vector<int64_t> p2(n);
    std::vector<double> r2(static_cast<size_t>(n) * K_ * 3);
    for (int64_t j = 0; j < n; ++j) {
      p2[j] = perm_[key[j].second];
      std::copy(rec(key[j].second), rec(key[j].second) + 3 * K_,
                &r2[static_cast<size_t>(j) * K_ * 3]);
    }
    std::copy(p2.begin(), p2.end(), perm_.begin() + lo);
    std::copy(r2.begin(), r2.end(), rec(lo));
    return lo + mid;
  }

  // Builds things [lo, hi) (moments m) into out[idx]; the first `par_levels` levels build their
  // two subtrees in parallel (build_children_in_parallel). Returns the depth of the subtree.
  int build(std::vector<ObbNode>& out, int32_t idx, int64_t lo, int64_t hi, int depth,
            int par_levels, const double* m) {
    ObbNode node;
    double mneg[9], mpos[9];
    const bool leaf = make(node, lo, hi, m, mneg, mpos);
    node.child = -1;
    node.first = static_cast<int32_t>(lo);
    node.count = static_cast<int32_t>(hi - lo);
    out[idx] = node;
    if (leaf) return depth;
    bool sign_split;
    const int64_t mid = partition(lo, hi, depth, sign_split);
    if (!sign_split) {
      moments_of(lo, mid, mneg);
      moments_of(mid, hi, mpos);
    }
    const int32_t child = static_cast<int32_t>(out.size());
    out.resize(out.size() + 2);
    out[idx].child = child;
    if (par_levels > 0 && hi - lo > 20000) {
      return build_children_in_parallel(
          out, child,
          [&](std::vector<ObbNode>& o, int32_t i) {
            return build(o, i, lo, mid, depth + 1, par_levels - 1, mneg);
          },
          [&](std::vector<ObbNode>& o, int32_t i) {
            return build(o, i, mid, hi, depth + 1, par_levels - 1, mpos);
          });
    }
    const int dl = build(out, child, lo, mid, depth + 1, par_levels, mneg);
    const int dr = build(out, child + 1, mid, hi, depth + 1, par_levels, mpos);
    return std::max(dl, dr);
  }
};

// ---------------------------------------------------------------------------------------------
template <class Things>
std::unique_ptr<Index> make_index(const std::string& kind, const BuildInput& in,
                                  const BuildOptions& opt) {
  if (kind == "linear") return std::make_unique<LinearSearch<Things>>(in, opt);
  if (kind == "sphere") return std::make_unique<BoundingSphereSearch<Things>>(in, opt);
  if (kind == "octree") return std::make_unique<Octree<Things>>(in, opt);
  if (kind == "kdtree") return std::make_unique<KDTree<Things>>(in, opt);
  if (kind == "covtree") return std::make_unique<CovarianceTree<Things>>(in, opt);
  throw std::invalid_argument("unknown search strategy '" + kind + "'");
}

}  // namespace spatial
