#include "cokoslam/raster/simd_dispatch.hpp"

#include <atomic>

namespace coko::raster {

namespace {
std::atomic<bool> g_simd_enabled{true};

bool cpu_has_avx2() {
#if COKO_HAVE_AVX2_VARIANT
  static const bool has = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return has;
#else
  return false;
#endif
}
}  // namespace

bool use_avx2() { return g_simd_enabled.load(std::memory_order_relaxed) && cpu_has_avx2(); }

void set_simd_enabled(bool enabled) { g_simd_enabled.store(enabled, std::memory_order_relaxed); }

}  // namespace coko::raster
