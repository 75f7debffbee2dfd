// Scores of the registration's global search (pipeline.register.search._score_table): for every
// (lumen position, rotation) pair, the agreement of the log scales that the table's wall depths
// give the cloud's rays. Each value is bit-identical to the numpy expression it replaces (the
// same float32 depths widened to double, numpy's median, the mean summed in the order numpy
// sums it there), so the hypotheses kept, ties included, do not change.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <mutex>
#include <queue>
#include <vector>

#include "parallel.hpp"

namespace spatial {

struct RayTableInput {
  const float* log_depth;  // (J_all, C) log wall depth per position and cube-map cell
  int64_t n_cells;         // C
  const int64_t* positions;  // (J) rows of log_depth to score
  int64_t n_positions;
  const int64_t* cells;  // (R, M) cube-map cell of each ray under each rotation
  int64_t n_rotations, n_rays;
  const double* log_length;  // (M) log ray lengths in the cloud
  const double* weight;      // (M) ray length over the median length
  double tol, log_lo, log_hi;
};

namespace detail {

// Score of position row `row` under the rotation whose cells are `c` (M of them); `lr` and
// `sorted` are scratch of M entries. The median is numpy's: the middle value, or the mean of
// the two middle values. Each value goes to its rank (the values below it, and the equal ones
// before it): a permutation into sorted order without data-dependent branches. On a dozen
// rays that beat an insertion sort, whose comparisons of random values mispredict (the whole
// selection of 44 M hypotheses: 3.4 s against 2.7 s, measured on a loaded machine).
inline double ray_score(const RayTableInput& in, const float* row, const int64_t* c, double* lr,
                        double* sorted) {
  const int64_t M = in.n_rays;
  for (int64_t m = 0; m < M; ++m) lr[m] = static_cast<double>(row[c[m]]) - in.log_length[m];
  for (int64_t m = 0; m < M; ++m) {
    const double x = lr[m];
    int64_t rank = 0;
    for (int64_t k = 0; k < m; ++k) rank += lr[k] <= x;
    for (int64_t k = m + 1; k < M; ++k) rank += lr[k] < x;
    sorted[rank] = x;
  }
  const int64_t h = M / 2;
  const double med = (M % 2) ? sorted[h] : (sorted[h - 1] + sorted[h]) / 2.0;
  if (!(med >= in.log_lo && med <= in.log_hi)) return -std::numeric_limits<double>::infinity();
  int64_t cnt = 0;
  // in ray order: numpy reduces the gathered (J, R, M) array, whose ray axis its fancy
  // indexing lays out outermost in memory, one ray at a time (no pairwise summation)
  double sum = 0.0;
  for (int64_t m = 0; m < M; ++m) {
    const double dev = std::abs(lr[m] - med) * in.weight[m];
    cnt += dev < in.tol;
    sum += std::min(dev, in.tol);
  }
  const double dv = sum / static_cast<double>(M);
  return static_cast<double>(cnt) - dv / in.tol;
}

// Scratch of M doubles on the stack for the usual dozen rays, on the heap beyond.
struct Scratch {
  std::array<double, 64> a{}, b{};
  std::vector<double> va, vb;
  double* lr;
  double* sorted;
  explicit Scratch(int64_t M) {
    if (M <= 64) {
      lr = a.data();
      sorted = b.data();
    } else {
      va.resize(M);
      vb.resize(M);
      lr = va.data();
      sorted = vb.data();
    }
  }
};

}  // namespace detail

// out (J, R): count of rays within tol of the median log scale minus the mean clipped deviation
// over tol; -inf where the median scale lies outside [log_lo, log_hi].
inline void ray_table_scores(const RayTableInput& in, double* out, int threads) {
  const int64_t R = in.n_rotations;
  parallel_for(in.n_positions, threads, 8, [&](int64_t begin, int64_t end) {
    detail::Scratch s(in.n_rays);
    for (int64_t j = begin; j < end; ++j) {
      const float* row = in.log_depth + in.positions[j] * in.n_cells;
      for (int64_t r = 0; r < R; ++r)
        out[j * R + r] = detail::ray_score(in, row, in.cells + r * in.n_rays, s.lr, s.sorted);
    }
  });
}

// A kept hypothesis: its score and flat index j * R + r (j into the positions scored).
struct ScoredKey {
  double score;
  int64_t index;
};

// The strict order of the selection: higher score first, then lower index. With no ties left,
// the kept set and its order do not depend on how the work was split.
inline bool better(const ScoredKey& a, const ScoredKey& b) {
  return a.score > b.score || (a.score == b.score && a.index < b.index);
}

// The `keep` best finite-scored hypotheses of ray_table_scores, best first (never the whole
// (J, R) array: memory stays O(keep) per block of positions).
inline std::vector<ScoredKey> ray_table_top(const RayTableInput& in, int64_t keep, int threads) {
  const int64_t R = in.n_rotations, J = in.n_positions;
  std::vector<ScoredKey> kept;
  if (keep <= 0 || J == 0 || R == 0) return kept;
  std::mutex mu;
  // about 64 blocks of positions (their size depends on J alone): each keeps its own best `keep`
  // in a heap whose top is the worst kept, and hands them over when done
  const int64_t block = std::max<int64_t>(8, (J + 63) / 64);
  parallel_for(J, threads, block, [&](int64_t begin, int64_t end) {
    detail::Scratch s(in.n_rays);
    std::priority_queue<ScoredKey, std::vector<ScoredKey>, decltype(&better)> heap(&better);
    for (int64_t j = begin; j < end; ++j) {
      const float* row = in.log_depth + in.positions[j] * in.n_cells;
      for (int64_t r = 0; r < R; ++r) {
        const double sc = detail::ray_score(in, row, in.cells + r * in.n_rays, s.lr, s.sorted);
        if (!std::isfinite(sc)) continue;
        const ScoredKey k{sc, j * R + r};
        if (static_cast<int64_t>(heap.size()) < keep) {
          heap.push(k);
        } else if (better(k, heap.top())) {
          heap.pop();
          heap.push(k);
        }
      }
    }
    std::vector<ScoredKey> mine;
    mine.reserve(heap.size());
    while (!heap.empty()) {
      mine.push_back(heap.top());
      heap.pop();
    }
    std::lock_guard<std::mutex> lock(mu);
    kept.insert(kept.end(), mine.begin(), mine.end());
    if (static_cast<int64_t>(kept.size()) > 4 * keep) {  // bound the pool between merges
      std::nth_element(kept.begin(), kept.begin() + (keep - 1), kept.end(), better);
      kept.resize(keep);
    }
  });
  if (static_cast<int64_t>(kept.size()) > keep) {
    std::nth_element(kept.begin(), kept.begin() + (keep - 1), kept.end(), better);
    kept.resize(keep);
  }
  std::sort(kept.begin(), kept.end(), better);
  return kept;
}

}  // namespace spatial
