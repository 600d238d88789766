// Work split over XLA:CPU's intra-op threads inside an FFI handler.
#ifndef MSJAX_KERNELS_PARALLEL_FOR_H_
#define MSJAX_KERNELS_PARALLEL_FOR_H_

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>

#include "xla/ffi/api/ffi.h"

namespace msjax {

// Runs worker(item) for item in [0, count) on the calling thread and on
// XLA's intra-op threads; each thread makes its own worker (and so its own
// scratch) with make_worker() when it takes its first item. The caller takes
// items too and returns when all are done, so it never waits for a thread
// that XLA has not started; a task that starts after that finds no items and
// touches nothing but the shared counters. When XLA's other threads are busy
// with ops that run beside this one (the DPT heads' ops beside the encoder's
// next block, in the train step), the caller does most items itself: one
// ViT-S layer's kernel took 71-84 ms there against 45 ms alone at batch 2.
// Threads of our own (std::thread) took 48-64 ms there but did not make the
// step faster (bench/ab_setting.py, 8 pairs), and would cost a thread start
// per call and core on a large machine.
template <typename MakeWorker>
void ParallelFor(xla::ffi::ThreadPool& pool, int64_t count, const MakeWorker& make_worker) {
  struct State {
    std::atomic<int64_t> next{0}, done{0};
    std::mutex mutex;
    std::condition_variable all_done;
  };
  auto state = std::make_shared<State>();
  auto work = [state, count, &make_worker]() {
    std::optional<decltype(make_worker())> worker;
    for (int64_t item; (item = state->next.fetch_add(1)) < count;) {
      if (!worker) worker.emplace(make_worker());
      (*worker)(item);
      if (state->done.fetch_add(1) + 1 == count) {
        std::lock_guard<std::mutex> lock(state->mutex);
        state->all_done.notify_all();
      }
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), count) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work(); });
  work();
  std::unique_lock<std::mutex> lock(state->mutex);
  state->all_done.wait(lock, [&] { return state->done.load() == count; });
}

}  // namespace msjax

#endif  // MSJAX_KERNELS_PARALLEL_FOR_H_
