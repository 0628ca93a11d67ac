// no-math-errno makes each lane's sqrt one instruction (lanes.hpp), no-trapping-math lets GCC
// keep the scalar float64 selects branch-free. Neither option changes a computed value (FP
// exception flags and errno are never read). fp-contract=off: multiply-adds are fused only where
// the source says so (mul_add), identically in the forward and the backward kernel. The pragma
// comes first so that every inline function of this file sees the same setting.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math", "no-math-errno", "fp-contract=off")
// 32-byte lane vectors in the portable build draw ABI notes; they never cross an ABI boundary.
#pragma GCC diagnostic ignored "-Wpsabi"
#endif
#include "cokoslam/raster/rasterize_fwd.hpp"

#include <omp.h>

#include <algorithm>
#include <vector>

#include "cokoslam/raster/composite_avx512.hpp"
#include "cokoslam/raster/fwd_tile.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"

namespace coko::raster {

namespace {

COKO_TARGET_AVX2_FMA void fwd_tile_avx2(int64_t t, const BinsView& bins, const Splat<float>* splats,
                                         const CompositeParams& p, FwdScratch<float>& scratch, float* out_rgb,
                                         float* out_depth, float* out_alpha, float* out_T, int32_t* out_last,
                                         TileRecord* rec) {
  fwd_tile<float, kLanes, kAvx2ChunkWidth, true>(t, bins, splats, p, scratch, out_rgb, out_depth, out_alpha, out_T, out_last,
                                                 rec);
}

// Portable variant: SSE2 vectors of floats, or scalars for float64.
template <typename S>
void fwd_tile_generic(int64_t t, const BinsView& bins, const Splat<S>* splats, const CompositeParams& p,
                      FwdScratch<S>& scratch, S* out_rgb, S* out_depth, S* out_alpha, S* out_T, int32_t* out_last,
                      TileRecord* rec) {
  fwd_tile<S, sizeof(S) == 4 ? kPortableLanes : 1, sizeof(S) == 4 ? kPortableLanes : 1, false>(t, bins, splats, p, scratch, out_rgb, out_depth, out_alpha,
                                                          out_T, out_last, rec);
}

}  // namespace

template <typename S>
void rasterize_forward(const S* means2d, const S* conics, const S* opacities, const S* colors, const S* depths,
                       const int32_t* radii, int64_t n, const BinsView& bins, const CompositeParams& p, S* out_rgb,
                       S* out_depth, S* out_alpha, S* out_T, int32_t* out_last, int num_threads,
                       CompositeRecord* record) {
  std::vector<Splat<S>>& splats = reusable_buffer<Splat<S>, 0>();
  make_splats(means2d, conics, opacities, colors, depths, radii, n, p, num_threads, splats);
  auto tile_fn = &fwd_tile_generic<S>;
  if constexpr (sizeof(S) == 4) {
    const SimdLevel level = simd_level();
    if (level >= SimdLevel::avx2) tile_fn = &fwd_tile_avx2;
#if COKO_HAVE_AVX512_VARIANT
    if (level == SimdLevel::avx512) tile_fn = &fwd_tile_avx512;
#endif
  }
  const int64_t n_tiles = int64_t(tiles_x(p)) * tiles_y(p);
  if (record) {
    record->variant = composite_variant<S>();
    record->n_tiles = n_tiles;
    record->n_isect = bins.n_isect;
    record->tiles.resize(n_tiles);
  }
  // Tiles are independent and each writes only its own pixels: any schedule gives the same bits.
#pragma omp parallel num_threads(threads_for(bins.n_isect, 2048, num_threads))
  {
    thread_local FwdScratch<S> scratch;  // reused across calls (OpenMP threads persist)
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < n_tiles; ++t)
      tile_fn(t, bins, splats.data(), p, scratch, out_rgb, out_depth, out_alpha, out_T, out_last,
              record ? &record->tiles[t] : nullptr);
  }
}

template void rasterize_forward<float>(const float*, const float*, const float*, const float*, const float*,
                                       const int32_t*, int64_t, const BinsView&, const CompositeParams&, float*,
                                       float*, float*, float*, int32_t*, int, CompositeRecord*);
template void rasterize_forward<double>(const double*, const double*, const double*, const double*, const double*,
                                        const int32_t*, int64_t, const BinsView&, const CompositeParams&, double*,
                                        double*, double*, double*, int32_t*, int, CompositeRecord*);

}  // namespace coko::raster
