// Dynamic scheduling of index ranges over std::threads (the calling thread works too).
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

namespace spatial {

inline int default_threads() {
  const unsigned n = std::thread::hardware_concurrency();
  return n == 0 ? 1 : static_cast<int>(n);
}

// Calls f(begin, end) on chunks of [0, n) from `threads` threads.
template <class F>
void parallel_for(int64_t n, int threads, int64_t chunk, F&& f) {
  if (threads <= 0) threads = default_threads();
  const int64_t n_chunks = (n + chunk - 1) / chunk;
  threads = static_cast<int>(std::min<int64_t>(threads, n_chunks));
  if (threads <= 1) {  // same chunks as the threaded path: results do not depend on threads
    for (int64_t b = 0; b < n; b += chunk) f(b, std::min(n, b + chunk));
    return;
  }
  std::atomic<int64_t> next{0};
  auto worker = [&]() {
    for (;;) {
      const int64_t b = next.fetch_add(chunk);
      if (b >= n) break;
      f(b, std::min(n, b + chunk));
    }
  };
  std::vector<std::thread> pool;
  pool.reserve(threads - 1);
  for (int t = 1; t < threads; ++t) pool.emplace_back(worker);
  worker();
  for (auto& t : pool) t.join();
}

}  // namespace spatial
