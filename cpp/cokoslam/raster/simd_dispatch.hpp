// Runtime choice between the portable build (x86-64 baseline: SSE2) and an AVX2 build of the
// compositing loops and the mapping loss. COKO_TARGET_AVX2 does not enable FMA: the mapping loss's
// AVX2 and portable variants round every operation the same way. The compositing kernels' AVX2
// variants (COKO_TARGET_AVX2_FMA) use fused multiply-adds, but only where the source asks for one
// (mul_add in lanes.hpp; their files compile with fp-contract=off), so the forward and backward
// kernels still recompute bitwise-identical alphas (they must agree on every skip and stop
// decision); the portable variants stay unfused.
#pragma once

namespace coko::raster {

// Pixels per chunk in the compositing kernels: one AVX2 register of floats, and one SSE2
// register in the portable build (which has too few registers for 8-wide state).
constexpr int kLanes = 8;
constexpr int kPortableLanes = 4;

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define COKO_INLINE inline __attribute__((always_inline))
#define COKO_TARGET_AVX2 __attribute__((target("avx2")))
#define COKO_TARGET_AVX2_FMA __attribute__((target("avx2,fma")))
#define COKO_HAVE_AVX2_VARIANT 1
#else
#define COKO_INLINE inline
#define COKO_TARGET_AVX2
#define COKO_TARGET_AVX2_FMA
#define COKO_HAVE_AVX2_VARIANT 0
#endif

// True when the AVX2 variants run: the CPU has AVX2 and FMA (every x86 CPU with AVX2 has FMA3) and
// set_simd_enabled(false) was not called.
bool use_avx2();
// Tests and benchmarks switch to the portable variant with set_simd_enabled(false).
void set_simd_enabled(bool enabled);

}  // namespace coko::raster
