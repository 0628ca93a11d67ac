// The AVX-512 variants of the compositing kernels: fwd_tile and bwd_tile with 16 lanes (4x4 pixel
// chunks).
//
// Why a file of its own: GCC lowers a 64-byte vector operation inside a function compiled for the
// baseline target piecewise (lane by lane, with branches), before that function is inlined into
// an AVX-512 caller; a target attribute on the caller alone gave kernels 2-3x slower than AVX2.
// So everything that touches 64-byte vectors (the kernel templates and the lane helpers they
// call) must be compiled under an AVX-512 target, which a `#pragma GCC target` before their
// headers does. The standard headers come first so that their inline functions keep the
// baseline target. Only 16-lane instantiations are made here; the dispatchers call these
// functions only when the CPU has the instructions (simd_dispatch.hpp).
#if defined(__GNUC__) && !defined(__clang__)
// The same options as rasterize_fwd.cpp and rasterize_bwd.cpp (see there): the forward and
// backward kernels must round every operation alike.
#pragma GCC optimize("no-trapping-math", "no-math-errno", "fp-contract=off")
#pragma GCC diagnostic ignored "-Wpsabi"
#endif

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "cokoslam/raster/simd_dispatch.hpp"

#if COKO_HAVE_AVX512_VARIANT
#pragma GCC target("avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")

#include "cokoslam/raster/composite_avx512.hpp"

namespace coko::raster {

void fwd_tile_avx512(int64_t t, const BinsView& bins, const Splat<float>* splats, const CompositeParams& p,
                     FwdScratch<float>& scratch, float* out_rgb, float* out_depth, float* out_alpha, float* out_T,
                     int32_t* out_last, TileRecord* rec) {
  fwd_tile<float, kAvx512Lanes, kAvx512ChunkWidth, true>(t, bins, splats, p, scratch, out_rgb, out_depth, out_alpha,
                                                       out_T, out_last, rec);
}

template <bool GEOM>
void bwd_tile_avx512(int64_t t, const BinsView& bins, const Splat<float>* splats, const CompositeParams& p,
                     BwdScratch<float>& scratch, const float* final_T, const int32_t* last, const float* v_rgb,
                     const float* v_depth, const float* v_alpha, float* slots, const TileRecord* rec,
                     uint8_t* missing) {
  bwd_tile<float, kAvx512Lanes, kAvx512ChunkWidth, GEOM, true>(t, bins, splats, p, scratch, final_T, last, v_rgb,
                                                             v_depth, v_alpha, slots, rec, missing);
}

template void bwd_tile_avx512<true>(int64_t, const BinsView&, const Splat<float>*, const CompositeParams&,
                                    BwdScratch<float>&, const float*, const int32_t*, const float*, const float*,
                                    const float*, float*, const TileRecord*, uint8_t*);
template void bwd_tile_avx512<false>(int64_t, const BinsView&, const Splat<float>*, const CompositeParams&,
                                     BwdScratch<float>&, const float*, const int32_t*, const float*, const float*,
                                     const float*, float*, const TileRecord*, uint8_t*);

}  // namespace coko::raster
#endif
