// ParallelFor for the native kernels: fn(k) for k in [0, count) on the calling thread and up to
// (threads - 1) tasks on XLA's CPU thread pool, claiming k from an atomic counter; and L2Bytes, the
// per-core cache size their blocks are sized by.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>
#include <utility>

#include <unistd.h>

#include "xla/ffi/api/ffi.h"

namespace ematch_native {

// This CPU's L2 cache (per core) in bytes, or `fallback` where the C library does not say.
inline int64_t L2Bytes(int64_t fallback) {
  static const long v = sysconf(_SC_LEVEL2_CACHE_SIZE);
  return v > 0 ? static_cast<int64_t>(v) : fallback;
}

template <typename Fn>
void ParallelFor(xla::ffi::ThreadPool& pool, int64_t count, int64_t threads, Fn fn) {
  struct Work {
    Fn fn;
    int64_t count;
    std::atomic<int64_t> next{0}, done{0};
    Work(Fn f, int64_t c) : fn(std::move(f)), count(c) {}
    void Run() {
      for (int64_t k; (k = next.fetch_add(1, std::memory_order_relaxed)) < count;) {
        fn(k);
        done.fetch_add(1, std::memory_order_release);
      }
    }
  };
  if (count <= 0) return;
  auto work = std::make_shared<Work>(fn, count);
  const int64_t helpers = std::min({std::max<int64_t>(pool.num_threads(), 1) - 1, threads - 1, count - 1});
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([work] { work->Run(); });
  work->Run();
  // Only work that a running thread has claimed is waited for: a task that starts late finds none left,
  // so the caller cannot deadlock on a busy pool.
  while (work->done.load(std::memory_order_acquire) < count) std::this_thread::yield();
}

}  // namespace ematch_native
