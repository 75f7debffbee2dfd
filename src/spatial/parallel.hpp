// Threads of the closest-point core: one persistent pool shared by every call, and the two
// shapes of parallel work the core needs (parallel_for over index ranges, fork-join of two
// tasks in the tree builds).
//
// The pool starts no thread until a call asks for help and then grows to the number of helpers
// that concurrent calls want (capped), so a query never pays for thread creation after the
// first. Idle workers sleep on a condition variable. Each call queues its own helper tasks and
// works itself: when the caller has finished, it takes back the tasks that no worker has
// started and waits (on a condition variable) only for those that have. A call therefore never
// waits behind another call's work, nesting cannot deadlock, and calls from several Python
// threads at once share the workers safely. The split of the work into chunks does not depend
// on the number of threads, so neither does any result.
//
// Lifetime: the workers are joined when the module is unloaded (static destruction at exit);
// after a fork() the child, which has none of the parent's threads, forgets the pool and starts
// a new one on demand.
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <mutex>
#include <thread>
#include <vector>

#if !defined(_WIN32)
#include <pthread.h>
#endif

namespace spatial {

inline int default_threads() {
  const unsigned n = std::thread::hardware_concurrency();
  return n == 0 ? 1 : static_cast<int>(n);
}

class ThreadPool {
 public:
  // A unit of work queued by one call (`Call`) and run once by a worker or taken back.
  struct Call;
  struct Task {
    Call* call;
    void (*fn)(void*);
    void* arg;
  };
  // One call's bookkeeping (on the caller's stack): how many of its tasks a worker is running.
  struct Call {
    int running = 0;
    std::condition_variable done;
  };

  // Most workers the pool keeps (more requested helpers are done by the callers themselves).
  static constexpr int MAX_WORKERS = 256;

  ThreadPool() = default;
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  // Queues `count` runs of fn(arg) for `call` and wakes workers, starting new ones while the
  // queue holds more tasks than there are idle workers.
  void submit(Call& call, int count, void (*fn)(void*), void* arg) {
    std::unique_lock<std::mutex> lock(mutex_);
    if (stopping_) return;  // module unloading: the caller does the work alone
    for (int i = 0; i < count; ++i) queue_.push_back(Task{&call, fn, arg});
    while (static_cast<int64_t>(queue_.size()) > idle_ &&
           static_cast<int>(workers_.size()) < MAX_WORKERS) {
      workers_.emplace_back([this]() { work(); });
      ++idle_;  // counted idle from the start: it takes a task before it first sleeps
    }
    lock.unlock();
    for (int i = 0; i < count; ++i) wake_.notify_one();
  }

  // Takes back the call's tasks that no worker started and waits for those that did.
  // Returns how many were taken back (the caller runs them itself where they matter).
  int finish(Call& call) {
    std::unique_lock<std::mutex> lock(mutex_);
    const size_t before = queue_.size();
    queue_.erase(std::remove_if(queue_.begin(), queue_.end(),
                                [&](const Task& t) { return t.call == &call; }),
                 queue_.end());
    const int taken = static_cast<int>(before - queue_.size());
    call.done.wait(lock, [&]() { return call.running == 0; });
    return taken;
  }

  int n_workers() {
    std::lock_guard<std::mutex> lock(mutex_);
    return stopping_ ? 0 : static_cast<int>(workers_.size());
  }

  void shutdown() {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      stopping_ = true;
    }
    wake_.notify_all();
    for (auto& t : workers_)  // no submit() touches workers_ once stopping_ is set
      if (t.joinable()) t.join();
  }

  // fork() support: the child has only the forking thread; the parent's workers do not exist
  // there, so their std::thread objects must never be joined or destroyed.
  void lock_for_fork() { mutex_.lock(); }
  void unlock_after_fork() { mutex_.unlock(); }

 private:
  void work() {
    std::unique_lock<std::mutex> lock(mutex_);
    for (;;) {
      wake_.wait(lock, [&]() { return stopping_ || !queue_.empty(); });
      if (queue_.empty()) return;  // stopping, nothing left
      const Task task = queue_.front();
      queue_.pop_front();
      --idle_;
      ++task.call->running;
      lock.unlock();
      task.fn(task.arg);
      lock.lock();
      ++idle_;
      if (--task.call->running == 0) task.call->done.notify_all();
    }
  }

  std::mutex mutex_;
  std::condition_variable wake_;
  std::deque<Task> queue_;
  std::vector<std::thread> workers_;
  int64_t idle_ = 0;
  bool stopping_ = false;
};

namespace detail {

// The process's pool, created on first use. Neither the holder nor the pool is ever freed: a
// Python daemon thread may still be inside a query while the process exits, and must then find
// a stopped pool (it works alone), not freed memory.
struct PoolHolder {
  std::mutex mutex;
  ThreadPool* pool = nullptr;
  bool unloaded = false;
};

inline PoolHolder& holder() {
  static PoolHolder* h = new PoolHolder();
  return *h;
}

// Joins the workers when the module is unloaded (static destruction at exit or dlclose).
struct PoolJoiner {
  ~PoolJoiner() {
    PoolHolder& h = holder();
    ThreadPool* p;
    {
      std::lock_guard<std::mutex> lock(h.mutex);
      h.unloaded = true;
      p = h.pool;
    }
    if (p != nullptr) p->shutdown();
  }
};
inline PoolJoiner pool_joiner;

#if !defined(_WIN32)
inline void fork_prepare() {
  PoolHolder& h = holder();
  h.mutex.lock();
  if (h.pool != nullptr) h.pool->lock_for_fork();
}
inline void fork_parent() {
  PoolHolder& h = holder();
  if (h.pool != nullptr) h.pool->unlock_after_fork();
  h.mutex.unlock();
}
inline void fork_child() {
  PoolHolder& h = holder();
  if (h.pool != nullptr) {
    h.pool->unlock_after_fork();
    h.pool = nullptr;  // leaked on purpose: its threads live only in the parent
  }
  h.mutex.unlock();
}
#endif

}  // namespace detail

// The shared pool (created on first use), or nullptr once the module is being unloaded (callers
// then work alone).
inline ThreadPool* shared_pool() {
  detail::PoolHolder& h = detail::holder();
  std::lock_guard<std::mutex> lock(h.mutex);
  if (h.pool == nullptr && !h.unloaded) {
#if !defined(_WIN32)
    static const bool registered = [] {
      pthread_atfork(detail::fork_prepare, detail::fork_parent, detail::fork_child);
      return true;
    }();
    (void)registered;
#endif
    h.pool = new ThreadPool();
  }
  return h.pool;
}

// Number of workers the shared pool holds now (0 before the first threaded call).
inline int pool_workers() {
  detail::PoolHolder& h = detail::holder();
  ThreadPool* p;
  {
    std::lock_guard<std::mutex> lock(h.mutex);
    p = h.pool;
  }
  return p == nullptr ? 0 : p->n_workers();
}

// How parallel work gets its threads: the shared pool (default), or new std::threads for every
// call (the behaviour before the pool, kept as the benchmark's peer).
enum class Threading { pool, spawn };

// Calls f(begin, end) on the chunks [b, b + chunk) of [0, n), from `threads` threads (0: all
// cores), the calling thread included. Chunks are handed out dynamically; which thread runs a
// chunk never changes what the chunk computes.
template <class F>
void parallel_for(int64_t n, int threads, int64_t chunk, F&& f,
                  Threading how = Threading::pool) {
  if (threads <= 0) threads = default_threads();
  const int64_t n_chunks = (n + chunk - 1) / chunk;
  threads = static_cast<int>(std::min<int64_t>(threads, n_chunks));
  if (threads <= 1) {  // same chunks as the threaded path: results do not depend on threads
    for (int64_t b = 0; b < n; b += chunk) f(b, std::min(n, b + chunk));
    return;
  }
  struct Shared {
    std::atomic<int64_t> next{0};
    int64_t n, chunk;
    F* f;
    static void run(void* self) {
      Shared& s = *static_cast<Shared*>(self);
      for (;;) {
        const int64_t b = s.next.fetch_add(s.chunk);
        if (b >= s.n) break;
        (*s.f)(b, std::min(s.n, b + s.chunk));
      }
    }
  } shared;
  shared.n = n;
  shared.chunk = chunk;
  shared.f = &f;
  if (how == Threading::spawn) {
    std::vector<std::thread> spawned;
    spawned.reserve(threads - 1);
    for (int t = 1; t < threads; ++t) spawned.emplace_back(&Shared::run, &shared);
    Shared::run(&shared);
    for (auto& t : spawned) t.join();
    return;
  }
  ThreadPool* pool = shared_pool();
  if (pool == nullptr) {
    Shared::run(&shared);
    return;
  }
  ThreadPool::Call call;
  pool->submit(call, threads - 1, &Shared::run, &shared);
  try {
    Shared::run(&shared);
  } catch (...) {
    shared.next.store(n);  // the helpers stop at their next chunk
    pool->finish(call);
    throw;
  }
  pool->finish(call);  // tasks taken back here would find no chunk left: nothing to run
}

// Runs a() and b(), b possibly on a pool worker; returns when both are done. The tree builds
// use it for the two subtrees of their first levels.
template <class A, class B>
void fork_join(A&& a, B&& b) {
  ThreadPool* pool = shared_pool();
  if (pool == nullptr) {
    a();
    b();
    return;
  }
  struct Job {
    B* b;
    static void run(void* self) { (*static_cast<Job*>(self)->b)(); }
  } job{&b};
  ThreadPool::Call call;
  pool->submit(call, 1, &Job::run, &job);
  try {
    a();
  } catch (...) {
    pool->finish(call);
    throw;
  }
  if (pool->finish(call) > 0) b();  // no worker had started it: run it here
}

}  // namespace spatial
