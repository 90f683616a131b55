// Worker threads for jpbf's native kernels: a count from JPBF_NATIVE_THREADS (default: the
// hardware's), a pool of helper threads that the calls share, and a spinning barrier for
// kernels whose phases must not overlap.
#pragma once

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <cstdlib>
#include <mutex>
#include <thread>
#include <tuple>
#include <vector>

#include <unistd.h>

namespace jpbf {

// Scratch memory of the kernels, shared by the process. Each call site keeps a pool of idle
// buffers: a call borrows one, grows it as it needs, and gives it back when it ends, so that
// a step reuses the last step's memory whichever thread calls (XLA may call from any of its
// threads; a buffer freed and allocated again each call is paged in afresh, 2.3× the step at
// 100k particles), and a pool holds one buffer per call that ran at once. What the pools
// keep idle is capped, JPBF_NATIVE_SCRATCH_MB (default a quarter of the physical memory): a
// buffer given back past the cap is released.
inline size_t ScratchCapBytes() {
  static const size_t bytes = [] {
    if (const char* env = std::getenv("JPBF_NATIVE_SCRATCH_MB")) {
      const long long mb = std::atoll(env);
      return static_cast<size_t>(mb > 0 ? mb : 0) << 20;
    }
    const long pages = sysconf(_SC_PHYS_PAGES), page = sysconf(_SC_PAGESIZE);
    return pages > 0 && page > 0 ? static_cast<size_t>(pages) * page / 4 : size_t(1) << 30;
  }();
  return bytes;
}

inline std::atomic<size_t>& IdleScratchBytes() {
  static std::atomic<size_t> bytes{0};
  return bytes;
}

template <typename U>
size_t ScratchBytes(const std::vector<U>& buffer) {
  return buffer.capacity() * sizeof(U);
}

// One borrowed buffer of call site `Site` (`JPBF_SCRATCH` names it by its line).
template <typename Buffer, int Site>
class Scratch {
 public:
  Scratch() {
    std::lock_guard<std::mutex> lock(Mutex());
    auto& idle = Idle();
    if (!idle.empty()) {
      buffer = std::move(idle.back());
      idle.pop_back();
      IdleScratchBytes() -= ScratchBytes(buffer);
    }
  }
  ~Scratch() {
    const size_t bytes = ScratchBytes(buffer);
    std::lock_guard<std::mutex> lock(Mutex());
    if (IdleScratchBytes() + bytes <= ScratchCapBytes()) {
      IdleScratchBytes() += bytes;
      Idle().push_back(std::move(buffer));
    }  // else `buffer` is released here
  }
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;

  Buffer buffer;

 private:
  static std::vector<Buffer>& Idle() {
    static std::vector<Buffer> idle;
    return idle;
  }
  static std::mutex& Mutex() {
    static std::mutex mutex;
    return mutex;
  }
};

// `JPBF_SCRATCH(std::vector<float>, name);` declares `name`, a buffer borrowed for the call.
#define JPBF_SCRATCH_JOIN(a, b) a##b
#define JPBF_SCRATCH_NAME(a, b) JPBF_SCRATCH_JOIN(a, b)
#define JPBF_SCRATCH(type, name)                                                        \
  ::jpbf::Scratch<type, __LINE__> JPBF_SCRATCH_NAME(name##_scratch_, __LINE__);        \
  type& name = JPBF_SCRATCH_NAME(name##_scratch_, __LINE__).buffer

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

// Helper threads kept for the life of the process: RunWorkers hands them its ranges instead
// of starting threads per call (a start and join cost 80-150 us here, a few per cent of a
// 10k-particle step, which makes several calls). A helper that has finished spins a little
// (yielding) for the next call, which in a step comes within microseconds, then sleeps.
class __attribute__((visibility("hidden"))) Pool {  // one per library, not per process
 public:
  // The library's pool (a new one after a fork: threads do not survive it).
  static Pool& Get(int helpers) {
    static std::mutex creating;
    static Pool* pool = nullptr;
    std::lock_guard<std::mutex> lock(creating);
    if (pool == nullptr || pool->pid_ != getpid()) pool = new Pool(helpers);  // never freed
    return *pool;
  }

  int helpers() const { return helpers_; }

  // Runs call(context, w) on helper w for w in [1, workers) and returns once all have;
  // false, without running anything, while another call holds the pool.
  bool TryRun(int workers, void (*call)(const void*, int), const void* context,
              void (*own)(const void*), const void* own_context) {
    if (busy_.exchange(true, std::memory_order_acquire)) return false;
    call_ = call;
    context_ = context;
    workers_ = workers;
    pending_.store(helpers_, std::memory_order_relaxed);
    {
      std::lock_guard<std::mutex> lock(mutex_);
      generation_.fetch_add(1, std::memory_order_release);
    }
    wake_.notify_all();
    own(own_context);
    while (pending_.load(std::memory_order_acquire) != 0) std::this_thread::yield();
    busy_.store(false, std::memory_order_release);
    return true;
  }

 private:
  explicit Pool(int helpers) : helpers_(helpers), pid_(getpid()) {
    for (int w = 1; w <= helpers; ++w) std::thread([this, w] { Serve(w); }).detach();
  }

  void Serve(int index) {
    uint64_t seen = 0;
    for (;;) {
      const auto give_up = std::chrono::steady_clock::now() + std::chrono::microseconds(200);
      uint64_t now = generation_.load(std::memory_order_acquire);
      while (now == seen && std::chrono::steady_clock::now() < give_up) {
        std::this_thread::yield();
        now = generation_.load(std::memory_order_acquire);
      }
      if (now == seen) {
        std::unique_lock<std::mutex> lock(mutex_);
        wake_.wait(lock, [&] { return generation_.load(std::memory_order_acquire) != seen; });
        now = generation_.load(std::memory_order_acquire);
      }
      seen = now;
      if (index < workers_) call_(context_, index);
      pending_.fetch_sub(1, std::memory_order_release);
    }
  }

  const int helpers_;
  const pid_t pid_;
  std::atomic<bool> busy_{false};
  std::atomic<uint64_t> generation_{0};
  std::atomic<int> pending_{0};
  std::mutex mutex_;
  std::condition_variable wake_;
  // The job: written by the caller before the generation moves on, read by the helpers after.
  void (*call_)(const void*, int) = nullptr;
  const void* context_ = nullptr;
  int workers_ = 0;
};

// Runs body(worker, first, last) on `workers` threads over [0, n) split into equal ranges
// (the calling thread takes the first range) and waits for all of them: on the pool's
// helpers, or on threads of its own while another call holds the pool.
template <typename Body>
void RunWorkers(int workers, int64_t n, Body body) {
  if (workers <= 1) {
    body(0, int64_t{0}, n);
    return;
  }
  struct Job {
    Body* body;
    int workers;
    int64_t n;
  } job{&body, workers, n};
  auto range = [](const void* context, int w) {
    const Job& j = *static_cast<const Job*>(context);
    (*j.body)(w, j.n * w / j.workers, j.n * (w + 1) / j.workers);
  };
  auto own = [](const void* context) {
    const Job& j = *static_cast<const Job*>(context);
    (*j.body)(0, int64_t{0}, j.n / j.workers);
  };
  Pool& pool = Pool::Get(WorkerCount(int64_t{1} << 40) - 1);
  if (workers - 1 <= pool.helpers() && pool.TryRun(workers, range, &job, own, &job)) return;
  std::vector<std::thread> threads;
  threads.reserve(workers - 1);
  for (int w = 1; w < workers; ++w) {
    threads.emplace_back(body, w, n * w / workers, n * (w + 1) / workers);
  }
  body(0, int64_t{0}, n / workers);
  for (auto& t : threads) t.join();
}

}  // namespace jpbf
