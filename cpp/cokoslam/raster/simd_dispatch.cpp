#include "cokoslam/raster/simd_dispatch.hpp"

#include <algorithm>
#include <atomic>

namespace coko::raster {

namespace {
std::atomic<int> g_simd_cap{int(SimdLevel::avx512)};

SimdLevel cpu_simd_level() {
#if COKO_HAVE_AVX2_VARIANT
  static const SimdLevel level = [] {
    if (!(__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))) return SimdLevel::generic;
#if COKO_HAVE_AVX512_VARIANT
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
        __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw"))
      return SimdLevel::avx512;
#endif
    return SimdLevel::avx2;
  }();
  return level;
#else
  return SimdLevel::generic;
#endif
}
}  // namespace


SimdLevel simd_level() {
  return SimdLevel(std::min(int(cpu_simd_level()), g_simd_cap.load(std::memory_order_relaxed)));
}

void set_simd_level(SimdLevel cap) { g_simd_cap.store(int(cap), std::memory_order_relaxed); }

}  // namespace coko::raster
