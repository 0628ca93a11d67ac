// How many OpenMP threads a kernel call starts.
#pragma once
#include <omp.h>

#include <algorithm>
#include <cstdint>

namespace coko::raster {

// Threads worth starting for `work` items when each thread should get at least `min_per_thread`:
// starting a team costs microseconds, and on a busy machine each barrier can wait for a whole
// scheduler slice, so small calls (gradcheck, tiny views) run on one thread.
// num_threads <= 0 means all OpenMP threads. Results never depend on the count.
inline int threads_for(int64_t work, int64_t min_per_thread, int num_threads) {
  if (num_threads <= 0) num_threads = omp_get_max_threads();
  const int64_t useful = std::max<int64_t>(1, work / min_per_thread);
  return int(std::min<int64_t>(num_threads, useful));
}

}  // namespace coko::raster
