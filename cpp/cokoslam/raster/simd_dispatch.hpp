// Runtime choice between the portable build (x86-64 baseline: SSE2) and an AVX2 build of the
// compositing loops. The AVX2 variant deliberately does not enable FMA: without fused
// multiply-adds both variants round every operation the same way, and the forward and backward
// kernels recompute bitwise-identical alphas (they must agree on every skip and stop decision).
#pragma once

namespace coko::raster {

// Pixels per chunk in the compositing kernels: one AVX2 register of floats, and one SSE2
// register in the portable build (which has too few registers for 8-wide state).
constexpr int kLanes = 8;
constexpr int kPortableLanes = 4;

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define COKO_INLINE inline __attribute__((always_inline))
#define COKO_TARGET_AVX2 __attribute__((target("avx2")))
#define COKO_HAVE_AVX2_VARIANT 1
#else
#define COKO_INLINE inline
#define COKO_TARGET_AVX2
#define COKO_HAVE_AVX2_VARIANT 0
#endif

// True when the AVX2 variant runs: the CPU has AVX2 and set_simd_enabled(false) was not called.
bool use_avx2();
// Tests and benchmarks switch to the portable variant with set_simd_enabled(false).
void set_simd_enabled(bool enabled);

}  // namespace coko::raster
