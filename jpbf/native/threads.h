// Worker threads for jpbf's native kernels: a count from JPBF_NATIVE_THREADS (default: the
// hardware's), and a spinning barrier for kernels whose phases must not overlap.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <thread>
#include <vector>

namespace jpbf {

inline int WorkerCount(int64_t n) {
  static const int configured = [] {
    const char* env = std::getenv("JPBF_NATIVE_THREADS");
    int value = env ? std::atoi(env) : 0;
    if (value <= 0) value = static_cast<int>(std::thread::hardware_concurrency());
    return std::max(1, value);
  }();
  // Below a few thousand particles a thread costs more than it saves.
  int64_t useful = std::max<int64_t>(1, n / 2048);
  return static_cast<int>(std::min<int64_t>(configured, useful));
}

// Sense-reversing barrier. Spins (yielding) rather than sleeping: the phases it separates
// last tens of microseconds to milliseconds, shorter than a futex wake-up is worth.
class Barrier {
 public:
  explicit Barrier(int count) : count_(count) {}
  void Wait() {
    if (count_ == 1) return;
    const int generation = generation_.load(std::memory_order_acquire);
    if (arrived_.fetch_add(1, std::memory_order_acq_rel) + 1 == count_) {
      arrived_.store(0, std::memory_order_relaxed);
      generation_.fetch_add(1, std::memory_order_acq_rel);
      return;
    }
    while (generation_.load(std::memory_order_acquire) == generation) std::this_thread::yield();
  }

 private:
  const int count_;
  std::atomic<int> arrived_{0};
  std::atomic<int> generation_{0};
};

// Runs body(worker, first, last) on `workers` threads over [0, n) split into equal ranges
// (the calling thread takes the first range) and waits for all of them.
template <typename Body>
void RunWorkers(int workers, int64_t n, Body body) {
  if (workers <= 1) {
    body(0, int64_t{0}, n);
    return;
  }
  std::vector<std::thread> threads;
  threads.reserve(workers - 1);
  for (int w = 1; w < workers; ++w) {
    threads.emplace_back(body, w, n * w / workers, n * (w + 1) / workers);
  }
  body(0, int64_t{0}, n / workers);
  for (auto& t : threads) t.join();
}

}  // namespace jpbf
