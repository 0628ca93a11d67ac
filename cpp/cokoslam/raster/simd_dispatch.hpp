// Runtime choice between the portable build (x86-64 baseline: SSE2), an AVX2 build and an AVX-512
// build of the compositing loops, and between portable and AVX2 for the mapping loss.
// COKO_TARGET_AVX2 does not enable FMA: the mapping loss's AVX2 and portable variants round every
// operation the same way. The compositing kernels' AVX2 and AVX-512 variants use fused
// multiply-adds, but only where the source asks for one (mul_add in lanes.hpp; their files compile
// with fp-contract=off), so the forward and backward kernels still recompute bitwise-identical
// alphas (they must agree on every skip and stop decision); the portable variants stay unfused.
// The AVX2 and AVX-512 variants compute each pixel with the same operations, so their images are
// bitwise equal; their gradients differ only in the order of the per-lane sums.
#pragma once

namespace coko::raster {

// Pixels per chunk in the compositing kernels: one AVX2 register of floats, one AVX-512 register,
// and one SSE2 register in the portable build (which has too few registers for 8-wide state).
constexpr int kLanes = 8;
constexpr int kAvx512Lanes = 16;
constexpr int kPortableLanes = 4;
// Chunk widths (ChunkShape in composite_common.hpp): AVX2 chunks are 4x2 pixels, AVX-512 chunks
// 4x4, the portable build's a row of 4 (unchanged, not measured). Chosen on a demo run's 12
// submaps and the room scene, one forward+backward each, all shapes in one process through a
// temporary switch (not kept): AVX2 4x2 1.03-1.05x faster than 8x1; AVX-512 4x4 1.15-1.18x
// faster than AVX2 8x1, where 8x2 gave 1.11-1.14x and 16x1 1.01-1.04x. This build against the
// previous one: BENCHMARKS.md, "The compositing kernels in AVX-512, in square chunks".
constexpr int kAvx2ChunkWidth = 4;
constexpr int kAvx512ChunkWidth = 4;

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
// The AVX-512 variant needs GCC's `#pragma GCC target` over a whole file (composite_avx512.cpp).
#if COKO_HAVE_AVX2_VARIANT && !defined(__clang__)
#define COKO_HAVE_AVX512_VARIANT 1
#else
#define COKO_HAVE_AVX512_VARIANT 0
#endif

// Ordered: each level's kernels need the instructions of the ones before it.
enum class SimdLevel : int { generic = 0, avx2 = 1, avx512 = 2 };

// The best level this CPU and build support (avx2: AVX2 and FMA; avx512: also AVX-512 F, VL, DQ and
// BW), capped by set_simd_level.
SimdLevel simd_level();
// The compositing kernels run at simd_level(); the mapping loss has no AVX-512 variant.
inline bool use_avx2() { return simd_level() >= SimdLevel::avx2; }
// Caps the level (tests and benchmarks compare the variants; a higher cap than the CPU allows
// has no effect beyond what it supports).
void set_simd_level(SimdLevel cap);
// The former switch: false caps at generic, true lifts the cap.
inline void set_simd_enabled(bool enabled) { set_simd_level(enabled ? SimdLevel::avx512 : SimdLevel::generic); }

}  // namespace coko::raster
