// A 4-wide search layout of a binary tree of oriented boxes (the covariance tree).
//
// The binary tree is collapsed so that every wide node holds up to four children (the nodes two
// levels down, or fewer where leaves come early), their oriented boxes stored in float32,
// structure-of-arrays, so that one pass tests all four (GCC/Clang vector extensions, simd.hpp:
// one SSE sequence on any x86-64; a scalar loop elsewhere). Half the levels, one vectorised test
// per level, less than half the bytes per box.
//
// Exactness. Every box distance is a lower bound of the exact distance from the query to the
// double-precision box, so the pruning never drops a box that could hold a closer thing (the
// things themselves are always tested in double). With q = p - g and c the box centre relative
// to the tree origin g, and S = sum|q_j| + sum|c_j| (in the units of the data), float rounding
// moves each local coordinate by at most ~10 eps_f * S (eps_f = 2^-24: the roundings of q and
// c, the difference, the rotation's float entries and its three products and sums); each box
// is enlarged by MU * S with MU = 4e-6 (about 67 eps_f). The enlargement is split into a
// per-box part (MU sum|c_j|, folded into the stored half extents, rounded up) and a per-query
// part (MU sum|q_j|). The slack left (~57 eps_f * S) also covers the rounding of the final
// subtraction, squares and sum (relative 5 eps_f of a distance that is itself at most S; when
// the half extent exceeds |l| the difference is negative and IEEE subtraction keeps its sign,
// so the box is visited).
// Queries so far away that float could overflow (sum|q_j| > 1e15) get an infinite margin:
// every box is visited (a linear search, still exact).
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

#include "simd.hpp"
#include "things.hpp"

namespace spatial {

constexpr float WIDE_MU = 4e-6f;
constexpr double WIDE_FAR = 1e15;

struct alignas(64) Obb4 {
  float R[9][4];      // R[3a+b][lane]: row a of the lane's frame (world -> local)
  float c[3][4];      // box centre minus the tree origin g
  float H[3][4];      // half extents + WIDE_MU * sum|c|, rounded up; -inf in an empty lane
  int32_t child[4];   // inner lane: index of its wide node; leaf or empty lane: -1
  int32_t first[4];   // leaf lane: first slot
  int32_t count[4];   // leaf lane: number of slots; inner or empty lane: 0
};

struct Query4 {
  float q[3];  // query minus g
  float mq;    // per-query margin WIDE_MU * sum|q_j| (inf for far queries)
};

inline Query4 make_query4(const double* p, const double* g) {
  Query4 Q;
  double s = 0.0;
  for (int i = 0; i < 3; ++i) {
    const double d = p[i] - g[i];
    Q.q[i] = static_cast<float>(d);
    s += std::fabs(d);
  }
  if (!(s <= WIDE_FAR)) {
    Q.q[0] = Q.q[1] = Q.q[2] = 0.0f;
    Q.mq = INFINITY;
  } else {
    Q.mq = static_cast<float>(s) * WIDE_MU * 1.0001f;
  }
  return Q;
}

// Lower bounds of the squared distances from the query to the four boxes.
#if SPATIAL_HAVE_V4
inline void dist2x4(const Obb4& n, const Query4& Q, float out[4]) {
  SPATIAL_COUNT(g_box_tests);
  const v4f d0 = Q.q[0] - load4(n.c[0]);
  const v4f d1 = Q.q[1] - load4(n.c[1]);
  const v4f d2 = Q.q[2] - load4(n.c[2]);
  v4f s = {0.0f, 0.0f, 0.0f, 0.0f};
  for (int a = 0; a < 3; ++a) {
    const v4f l = load4(n.R[3 * a]) * d0 + load4(n.R[3 * a + 1]) * d1 + load4(n.R[3 * a + 2]) * d2;
    // (a NaN, an infinite margin minus an infinite coordinate, gives 0: the box is visited)
    const v4f e = pos4(abs4(l) - load4(n.H[a]) - Q.mq);
    s += e * e;
  }
  store4(out, s);
}
#else
inline void dist2x4(const Obb4& n, const Query4& Q, float out[4]) {
  SPATIAL_COUNT(g_box_tests);
  for (int k = 0; k < 4; ++k) {
    const float d0 = Q.q[0] - n.c[0][k], d1 = Q.q[1] - n.c[1][k], d2 = Q.q[2] - n.c[2][k];
    float s = 0.0f;
    for (int a = 0; a < 3; ++a) {
      const float l = n.R[3 * a][k] * d0 + n.R[3 * a + 1][k] * d1 + n.R[3 * a + 2][k] * d2;
      const float x = (std::fabs(l) - n.H[a][k]) - Q.mq;
      const float e = x > 0.0f ? x : 0.0f;  // a NaN gives 0: the box is visited
      s += e * e;
    }
    out[k] = s;
  }
}
#endif

struct WideEntry {
  int32_t node;
  int32_t lane;
  double d2;
};

// at most 3 entries wait per wide level, and a wide level descends at least one binary level
// (binary depth <= MAX_SPLIT_DEPTH + log2(n) < 80)
constexpr int WIDE_STACK = 512;

// Searches the lanes of wide node `node` (all but `skip`) and their subtrees, nearest first.
template <class Things>
inline void search_wide(const std::vector<Obb4>& nodes, const Things& things, const Query4& Q,
                        const double* p, Hit& hit, int32_t node, int skip = -1) {
  WideEntry stack[WIDE_STACK];
  int sp = 0;
  for (;;) {
    const Obb4& nd = nodes[node];
    float d[4];
    dist2x4(nd, Q, d);
    // the lanes to visit, nearest first (insertion sort of at most four)
    WideEntry kids[4];
    int nk = 0;
    for (int k = 0; k < 4; ++k) {
      const double dk = static_cast<double>(d[k]);
      if (k != skip && dk < hit.d2) {
        int j = nk++;
        while (j > 0 && kids[j - 1].d2 > dk) {
          kids[j] = kids[j - 1];
          --j;
        }
        kids[j] = WideEntry{node, k, dk};
      }
    }
    skip = -1;
    // the farther ones wait on the stack; the nearest is taken now
    for (int j = nk - 1; j >= 1; --j) stack[sp++] = kids[j];
    bool have = nk > 0;
    WideEntry e = have ? kids[0] : WideEntry{0, 0, 0.0};
    for (;;) {
      if (!have) {
        while (sp > 0) {
          e = stack[--sp];
          if (e.d2 < hit.d2) {
            have = true;
            break;
          }
        }
        if (!have) return;
      }
      const Obb4& owner = nodes[e.node];
      const int32_t ch = owner.child[e.lane];
      if (ch >= 0) {
        node = ch;
        break;
      }
      const int64_t first = owner.first[e.lane], end = first + owner.count[e.lane];
      for (int64_t s = first; s < end; ++s) things.test(s, p, hit);
      have = false;
    }
  }
}

// The wide layout of a binary tree, with the links for bottom-up searches.
struct WideTree {
  std::vector<Obb4> nodes;
  std::vector<int32_t> parent;   // wide node -> 4 * parent + lane (-1 for the root)
  std::vector<int32_t> leaf_of;  // slot -> 4 * wide node + lane of its leaf
  double g[3] = {0, 0, 0};

  size_t nbytes() const {
    return nodes.capacity() * sizeof(Obb4) + (parent.capacity() + leaf_of.capacity()) * sizeof(int32_t);
  }

  // Node: a binary node with R[9], c[3], h[3] (double) and child / first / count.
  template <class Node>
  void build(const std::vector<Node>& bin, int64_t n_slots, const double* origin) {
    for (int i = 0; i < 3; ++i) g[i] = origin[i];
    nodes.clear();
    parent.clear();
    leaf_of.assign(n_slots, 0);
    if (bin.empty()) return;
    nodes.reserve(bin.size() / 2 + 1);
    if (bin[0].child < 0) {
      const int32_t lanes[1] = {0};
      make_node(bin, lanes, 1, -1);
    } else {
      expand(bin, 0, -1);
    }
    nodes.shrink_to_fit();
    parent.shrink_to_fit();
  }

  template <class Things>
  void search(const Things& things, const double* p, Hit& hit) const {
    if (nodes.empty()) return;
    const Query4 Q = make_query4(p, g);
    search_wide(nodes, things, Q, p, hit, 0);
  }

  // From the leaf of the seed hit.slot: that leaf, then the other lanes of every wide node on
  // the way up to the root (their subtrees top-down). Every other thing lies in exactly one of
  // them, so the answer equals the top-down search's.
  template <class Things>
  void search_from(const Things& things, const double* p, Hit& hit) const {
    const Query4 Q = make_query4(p, g);
    int32_t loc = leaf_of[hit.slot];
    int32_t node = loc >> 2;
    int lane = loc & 3;
    {
      const Obb4& nd = nodes[node];
      const int64_t first = nd.first[lane], end = first + nd.count[lane];
      for (int64_t s = first; s < end; ++s) things.test(s, p, hit);
    }
    for (;;) {
      search_wide(nodes, things, Q, p, hit, node, lane);
      loc = parent[node];
      if (loc < 0) return;
      node = loc >> 2;
      lane = loc & 3;
    }
  }

 private:
  static float round_up(double v) {
    float f = static_cast<float>(v);
    if (static_cast<double>(f) < v) f = std::nextafter(f, INFINITY);
    return f;
  }

  template <class Node>
  static double surface(const Node& b) {
    return b.h[0] * b.h[1] + b.h[1] * b.h[2] + b.h[0] * b.h[2];
  }

  // Wide node over the children of inner binary node b: its two children, the largest inner
  // ones replaced by their children until there are four lanes.
  template <class Node>
  int32_t expand(const std::vector<Node>& bin, int32_t b, int32_t parent_loc) {
    int32_t lanes[4] = {bin[b].child, bin[b].child + 1, -1, -1};
    int n = 2;
    while (n < 4) {
      int best = -1;
      double best_s = -1.0;
      for (int k = 0; k < n; ++k)
        if (bin[lanes[k]].child >= 0 && surface(bin[lanes[k]]) > best_s) {
          best_s = surface(bin[lanes[k]]);
          best = k;
        }
      if (best < 0) break;
      const int32_t c = bin[lanes[best]].child;
      lanes[best] = c;
      lanes[n++] = c + 1;
    }
    return make_node(bin, lanes, n, parent_loc);
  }

  template <class Node>
  int32_t make_node(const std::vector<Node>& bin, const int32_t* lanes, int n, int32_t parent_loc) {
    const int32_t w = static_cast<int32_t>(nodes.size());
    nodes.emplace_back();
    parent.push_back(parent_loc);
    Obb4 out;
    for (int k = 0; k < 4; ++k) {
      if (k >= n) {  // empty lane: never visited
        for (int i = 0; i < 9; ++i) out.R[i][k] = 0.0f;
        for (int i = 0; i < 3; ++i) {
          out.c[i][k] = 0.0f;
          out.H[i][k] = -INFINITY;
        }
        out.child[k] = -1;
        out.first[k] = 0;
        out.count[k] = 0;
        continue;
      }
      const Node& b = bin[lanes[k]];
      double sc = 0.0;
      for (int i = 0; i < 3; ++i) {
        out.c[i][k] = static_cast<float>(b.c[i] - g[i]);
        sc += std::fabs(static_cast<double>(out.c[i][k]));
      }
      for (int i = 0; i < 9; ++i) out.R[i][k] = static_cast<float>(b.R[i]);
      for (int i = 0; i < 3; ++i)
        out.H[i][k] = round_up((b.h[i] + WIDE_MU * sc) * (1.0 + 1e-6));
      out.child[k] = -1;
      out.first[k] = b.first;
      out.count[k] = b.child < 0 ? b.count : 0;
    }
    for (int k = 0; k < n; ++k) {
      const Node& b = bin[lanes[k]];
      if (b.child >= 0) {
        out.child[k] = expand(bin, lanes[k], 4 * w + k);
      } else {
        for (int64_t s = b.first; s < int64_t(b.first) + b.count; ++s)
          leaf_of[s] = 4 * w + k;
      }
    }
    nodes[w] = out;
    return w;
  }
};

}  // namespace spatial
