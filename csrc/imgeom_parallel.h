// The kernels' parallel loop: chunks claimed dynamically by a small pool, the caller taking part.
//
// Why not at::parallel_for: with OpenMP it splits the work statically and ends each region at
// a barrier. When another process holds a core, every region waits for a descheduled thread
// (a scheduler slice, milliseconds), and 2 threads ran 3x slower than 1 (measured on bundle
// adjustment, docs/backends.md). Here a worker that wakes late finds every chunk taken and
// nobody waits for it; a claimed chunk is the most anyone waits for.
//
// Results stay deterministic: callers that accumulate give each chunk its own accumulator and
// sum them in chunk order, and the chunk count depends on the thread count only.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <functional>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace imgeom {

namespace detail {

inline int& thread_override() {
  thread_local int n = 0;
  return n;
}

class Pool {
 public:
  static Pool& get() {
    static Pool* pool = new Pool();  // never destroyed: its threads live until the process ends
    return *pool;
  }

  // fn(c) for c in [0, count), on up to `threads` threads including the caller.
  void run(int64_t count, int threads, const std::function<void(int64_t)>& fn) {
    if (threads <= 1 || count <= 1) return serial(count, fn);
    std::unique_lock<std::mutex> submit(submit_, std::try_to_lock);
    if (!submit.owns_lock()) return serial(count, fn);  // nested, or another thread's job runs
    auto job = std::make_shared<Job>();
    job->fn = &fn;
    job->count = count;
    {
      std::lock_guard<std::mutex> lock(mutex_);
      while (static_cast<int>(workers_.size()) < threads - 1) {
        const int index = static_cast<int>(workers_.size());
        workers_.emplace_back([this, index] { loop(index); });
        workers_.back().detach();
      }
      job_ = job;
      wanted_ = threads - 1;
      ++generation_;
    }
    wake_.notify_all();
    work(*job);
    {
      std::unique_lock<std::mutex> lock(mutex_);
      finished_.wait(lock, [&] { return job->done.load(std::memory_order_acquire) >= job->count; });
      job_.reset();
    }
    if (job->error) std::rethrow_exception(job->error);
  }

 private:
  struct Job {
    const std::function<void(int64_t)>* fn = nullptr;
    int64_t count = 0;
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
    std::mutex error_mutex;
    std::exception_ptr error;
  };

  static void serial(int64_t count, const std::function<void(int64_t)>& fn) {
    for (int64_t c = 0; c < count; ++c) fn(c);
  }

  void work(Job& job) {
    for (;;) {
      const int64_t c = job.next.fetch_add(1, std::memory_order_relaxed);
      if (c >= job.count) return;
      try {
        (*job.fn)(c);
      } catch (...) {
        std::lock_guard<std::mutex> lock(job.error_mutex);
        if (!job.error) job.error = std::current_exception();
      }
      if (job.done.fetch_add(1, std::memory_order_acq_rel) + 1 == job.count) {
        std::lock_guard<std::mutex> lock(mutex_);  // the caller waits under it: no lost wake-up
        finished_.notify_all();
      }
    }
  }

  void loop(int index) {
    uint64_t seen = 0;
    for (;;) {
      std::shared_ptr<Job> job;
      {
        std::unique_lock<std::mutex> lock(mutex_);
        wake_.wait(lock, [&] { return generation_ != seen; });
        seen = generation_;
        if (index < wanted_) job = job_;
      }
      if (job) work(*job);
    }
  }

  std::mutex submit_;  // one job at a time
  std::mutex mutex_;
  std::condition_variable wake_, finished_;
  std::vector<std::thread> workers_;
  std::shared_ptr<Job> job_;
  uint64_t generation_ = 0;
  int wanted_ = 0;
};

}  // namespace detail

// Threads of the kernels: this thread's override (set_kernel_threads), else torch's setting.
inline int kernel_threads() {
  const int n = detail::thread_override();
  return n > 0 ? n : std::max(1, at::get_num_threads());
}

// Override the kernels' thread count on this thread (0: follow torch); returns the old override.
inline int set_kernel_threads(int n) {
  const int old = detail::thread_override();
  detail::thread_override() = std::max(0, n);
  return old;
}

// fn(c) for every chunk c in [0, count), in parallel.
template <typename F>
inline void run_chunks(int64_t count, const F& fn) {
  if (count <= 0) return;
  const std::function<void(int64_t)> f = [&](int64_t c) { fn(c); };
  detail::Pool::get().run(count, static_cast<int>(std::min<int64_t>(kernel_threads(), count)), f);
}

// [0, n) split into at most one chunk per thread of at least `grain` items each (one chunk when
// n < grain), for loops that give every chunk its own accumulator and sum them in chunk order:
// the split depends on n, the grain, the thread count and the items' costs only, so the sums are
// deterministic. Equal item counts, or (balanced) equal shares of a cost per item: a static split
// is only as fast as its costliest chunk (bundle adjustment's points: Ladybug's first half of the
// points holds 77% of the Schur complement's work, which capped 2 threads at 1.3x).
struct Chunks {
  int64_t count;
  std::vector<int64_t> bounds;  // count + 1: chunk c is [bounds[c], bounds[c + 1])

  explicit Chunks(int64_t n, int64_t grain = 64) : count(chunk_count(n, grain)), bounds(count + 1) {
    const int64_t size = (n + count - 1) / count;
    for (int64_t c = 0; c <= count; ++c) bounds[c] = std::min(n, c * size);
  }

  // cost(i) >= 0 of item i; each chunk gets about total / count of it (items stay in order).
  template <typename F>
  static Chunks balanced(int64_t n, int64_t grain, const F& cost) {
    Chunks ch(n, grain);
    if (ch.count == 1) return ch;
    double total = 0;
    for (int64_t i = 0; i < n; ++i) total += static_cast<double>(cost(i));
    double before = 0;
    int64_t c = 1;
    for (int64_t i = 0; i < n && c < ch.count; ++i) {
      while (c < ch.count && before >= total * static_cast<double>(c) / static_cast<double>(ch.count)) ch.bounds[c++] = i;
      before += static_cast<double>(cost(i));
    }
    for (; c < ch.count; ++c) ch.bounds[c] = n;
    return ch;
  }

  int64_t begin(int64_t c) const { return bounds[c]; }
  int64_t end(int64_t c) const { return bounds[c + 1]; }

 private:
  static int64_t chunk_count(int64_t n, int64_t grain) {
    return std::max<int64_t>(1, std::min<int64_t>(kernel_threads(), (n + grain - 1) / grain));
  }
};

// at::parallel_for's contract: f(b, e) over [begin, end) in blocks of at least `grain`
// (the last may be shorter), here 4 blocks per thread at most so that late threads balance.
template <typename F>
inline void parallel_for(int64_t begin, int64_t end, int64_t grain, const F& f) {
  const int64_t n = end - begin;
  if (n <= 0) return;
  const int64_t threads = kernel_threads();
  const int64_t blocks = std::max<int64_t>(1, std::min<int64_t>(4 * threads, n / std::max<int64_t>(grain, 1)));
  if (threads <= 1 || blocks <= 1) return f(begin, end);
  run_chunks(blocks, [&](int64_t c) { f(begin + n * c / blocks, begin + n * (c + 1) / blocks); });
}

// Advise transparent huge pages for the 2 MB-aligned interior of a fresh output of at least
// 8 MB, before its first write. Why: first-touch page faults of fresh 4 kB pages dominated the
// large kernels (a fresh 128 MB fill ~95 ms against ~17 ms on 2 MB pages, benchmarks/ops/profile.md);
// with the kernel's THP mode "madvise" nothing else asks for them. Only this buffer is
// advised; TORCH_IMGEOM_HUGEPAGES=0 turns it off.
inline bool huge_pages_enabled() {
  static const bool on = [] {
    const char* v = std::getenv("TORCH_IMGEOM_HUGEPAGES");
    return !(v && v[0] == '0' && v[1] == 0);
  }();
  return on;
}

inline void advise_huge_pages(void* data, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  if (bytes < 4 * kHuge || !huge_pages_enabled()) return;
  const uintptr_t begin = (reinterpret_cast<uintptr_t>(data) + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t end = (reinterpret_cast<uintptr_t>(data) + bytes) & ~(kHuge - 1);
  if (end > begin) madvise(reinterpret_cast<void*>(begin), end - begin, MADV_HUGEPAGE);  // advice: errors ignored
#else
  (void)data;
  (void)bytes;
#endif
}

// Whether the lane kernels write float64 outputs of at least 16 MB by non-temporal stores
// (imgeom_lane_loops.h's scatter_streamed): unless TORCH_IMGEOM_STREAM=0 at start or
// torch.ops.torch_imgeom._set_streaming(False) (benchmarks compare the two in one process).
// Why: an ordinary store reads each line before writing it, twice the traffic for outputs that
// leave the cache anyway. OPENCV's value and Jacobians at N = 1e6 into reused buffers (192 MB,
// float64, 1 thread): 29.2 -> 21.7 ms; OPENCV_FISHEYE 46.3 -> 41.0 ms (A/B in one process). Not
// float32: its kernels do twice the arithmetic per byte, and streaming measured no gain at 1
// thread and 1.2-2x slower at 2.
inline std::atomic<bool>& streaming_flag() {
  static std::atomic<bool> on{[] {
    const char* v = std::getenv("TORCH_IMGEOM_STREAM");
    return !(v && v[0] == '0' && v[1] == 0);
  }()};
  return on;
}
inline bool stream_outputs(int64_t bytes, size_t scalar_size) {
  return scalar_size == sizeof(double) && bytes >= (int64_t(16) << 20) &&
         streaming_flag().load(std::memory_order_relaxed);
}

// at::empty, with huge pages advised for a large result (advise_huge_pages).
inline at::Tensor empty_output(at::IntArrayRef sizes, const at::TensorOptions& options) {
  at::Tensor out = at::empty(sizes, options);
  advise_huge_pages(out.data_ptr(), out.nbytes());
  return out;
}

}  // namespace imgeom
