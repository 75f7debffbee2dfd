// Scores of the registration's global search (pipeline.register.search._score_table): for every
// (lumen position, rotation) pair, the agreement of the log scales that the table's wall depths
// give the cloud's rays. Each value is bit-identical to the numpy expression it replaces (the
// same float32 depths widened to double, numpy's median, the mean summed in the order numpy
// sums it there), so the hypotheses kept, ties included, do not change.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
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

// out (J, R): count of rays within tol of the median log scale minus the mean clipped deviation
// over tol; -inf where the median scale lies outside [log_lo, log_hi].
inline void ray_table_scores(const RayTableInput& in, double* out, int threads) {
  const int64_t R = in.n_rotations, M = in.n_rays;
  parallel_for(in.n_positions, threads, 8, [&](int64_t begin, int64_t end) {
    std::vector<double> lr(M), sorted(M), clipped(M);
    for (int64_t j = begin; j < end; ++j) {
      const float* row = in.log_depth + in.positions[j] * in.n_cells;
      for (int64_t r = 0; r < R; ++r) {
        const int64_t* c = in.cells + r * M;
        for (int64_t m = 0; m < M; ++m) lr[m] = static_cast<double>(row[c[m]]) - in.log_length[m];
        double med;
        sorted = lr;
        const int64_t h = M / 2;
        std::nth_element(sorted.begin(), sorted.begin() + h, sorted.end());
        if (M % 2) {
          med = sorted[h];
        } else {
          const double lo = *std::max_element(sorted.begin(), sorted.begin() + h);
          med = (lo + sorted[h]) / 2.0;
        }
        int64_t cnt = 0;
        for (int64_t m = 0; m < M; ++m) {
          const double dev = std::abs(lr[m] - med) * in.weight[m];
          cnt += dev < in.tol;
          clipped[m] = std::min(dev, in.tol);
        }
        // in ray order: numpy reduces the gathered (J, R, M) array, whose ray axis its fancy
        // indexing lays out outermost in memory, one ray at a time (no pairwise summation)
        double sum = 0.0;
        for (int64_t m = 0; m < M; ++m) sum += clipped[m];
        const double dv = sum / static_cast<double>(M);
        const double score = static_cast<double>(cnt) - dv / in.tol;
        out[j * R + r] = (med >= in.log_lo && med <= in.log_hi) ? score
                                                                 : -std::numeric_limits<double>::infinity();
      }
    }
  });
}

}  // namespace spatial
