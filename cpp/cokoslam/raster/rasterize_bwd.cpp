// See rasterize_fwd.cpp for why these options are set.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math", "no-math-errno", "fp-contract=off")
#pragma GCC diagnostic ignored "-Wpsabi"
#endif
#include "cokoslam/raster/rasterize_bwd.hpp"

#include <omp.h>

#include <algorithm>
#include <cstring>
#include <vector>

#include "cokoslam/raster/bwd_tile.hpp"
#include "cokoslam/raster/composite_avx512.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"

namespace coko::raster {

namespace {

// Lanes of the portable variant: one SSE2 register of floats, or scalars for float64.
template <typename S>
constexpr int lanes_for() {
  return sizeof(S) == 4 ? kPortableLanes : 1;
}

template <bool GEOM>
COKO_TARGET_AVX2_FMA void bwd_tile_avx2(int64_t t, const BinsView& bins, const Splat<float>* splats,
                                         const CompositeParams& p, BwdScratch<float>& scratch, const float* final_T,
                                         const int32_t* last, const float* v_rgb, const float* v_depth,
                                         const float* v_alpha, float* slots, const TileRecord* rec, uint8_t* missing) {
  bwd_tile<float, kLanes, kAvx2ChunkWidth, GEOM, true>(t, bins, splats, p, scratch, final_T, last, v_rgb, v_depth,
                                                       v_alpha, slots, rec, missing);
}

// Portable variant: vectors of kLanes floats (SSE2 pairs), or scalars for float64.
template <typename S, bool GEOM>
void bwd_tile_generic(int64_t t, const BinsView& bins, const Splat<S>* splats, const CompositeParams& p,
                      BwdScratch<S>& scratch, const S* final_T, const int32_t* last,
                      const S* v_rgb, const S* v_depth, const S* v_alpha, S* slots, const TileRecord* rec,
                      uint8_t* missing) {
  bwd_tile<S, lanes_for<S>(), lanes_for<S>(), GEOM, false>(t, bins, splats, p, scratch, final_T, last, v_rgb, v_depth, v_alpha, slots,
                                                           rec, missing);
}

}  // namespace

template <typename S>
void rasterize_backward(const S* means2d, const S* conics, const S* opacities, const S* colors, const S* depths,
                        const int32_t* radii, int64_t n, const BinsView& bins, const CompositeParams& p,
                        const S* final_T, const int32_t* last, const S* v_rgb, const S* v_depth, const S* v_alpha,
                        bool need_geometry, S* v_means2d, S* v_conics, S* v_opacities, S* v_colors, S* v_depths,
                        int num_threads, const CompositeRecord* record) {
  const int64_t n_tiles = int64_t(tiles_x(p)) * tiles_y(p);
  // The forward's record replaces gathering (and the splats) when this variant made it for these bins.
  if (record && !(record->variant == composite_variant<S>() && record->n_tiles == n_tiles &&
                  record->n_isect == bins.n_isect && int64_t(record->tiles.size()) == n_tiles))
    record = nullptr;
  std::vector<Splat<S>>& splats = reusable_buffer<Splat<S>, 0>();
  if (!record) make_splats(means2d, conics, opacities, colors, depths, radii, n, p, num_threads, splats);
  std::vector<S>& slots = reusable_buffer<S, 1>();
  slots.assign(size_t(bins.n_isect) * kSlotStride, S(0));

  auto tile_fn = need_geometry ? &bwd_tile_generic<S, true> : &bwd_tile_generic<S, false>;
  if constexpr (sizeof(S) == 4) {
    const SimdLevel level = simd_level();
    if (level >= SimdLevel::avx2) tile_fn = need_geometry ? &bwd_tile_avx2<true> : &bwd_tile_avx2<false>;
#if COKO_HAVE_AVX512_VARIANT
    if (level == SimdLevel::avx512) tile_fn = need_geometry ? &bwd_tile_avx512<true> : &bwd_tile_avx512<false>;
#endif
  }
  std::vector<uint8_t> missing(record ? n_tiles : 0, 0);
#pragma omp parallel num_threads(threads_for(bins.n_isect, 2048, num_threads))
  {
    thread_local BwdScratch<S> scratch;  // reused across calls (OpenMP threads persist)
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < n_tiles; ++t)
      tile_fn(t, bins, record ? nullptr : splats.data(), p, scratch, final_T, last, v_rgb, v_depth, v_alpha, slots.data(),
              record ? &record->tiles[t] : nullptr, record ? &missing[t] : nullptr);
  }
  // A record that lacks a batch some pixel used (not made by the forward of these outputs): all
  // again, gathering.
  if (record && std::find(missing.begin(), missing.end(), uint8_t(1)) != missing.end()) {
    rasterize_backward(means2d, conics, opacities, colors, depths, radii, n, bins, p, final_T, last, v_rgb, v_depth,
                       v_alpha, need_geometry, v_means2d, v_conics, v_opacities, v_colors, v_depths, num_threads,
                       static_cast<const CompositeRecord*>(nullptr));
    return;
  }

  // Per-Gaussian sums over its slots, in slot (tile) order.
#pragma omp parallel for num_threads(threads_for(n, 8192, num_threads)) schedule(static)
  for (int64_t g = 0; g < n; ++g) {
    S sum[kSlotSize] = {};
    for (int64_t s = bins.gauss_offsets[g]; s < bins.gauss_offsets[g + 1]; ++s)
      for (int j = 0; j < kSlotSize; ++j) sum[j] += slots[size_t(s) * kSlotStride + j];
    v_means2d[2 * g] = sum[kMx];
    v_means2d[2 * g + 1] = sum[kMy];
    v_conics[3 * g] = sum[kCa];
    v_conics[3 * g + 1] = sum[kCb];
    v_conics[3 * g + 2] = sum[kCc];
    v_opacities[g] = sum[kOp];
    v_colors[3 * g] = sum[kR];
    v_colors[3 * g + 1] = sum[kG];
    v_colors[3 * g + 2] = sum[kB];
    v_depths[g] = sum[kZ];
  }
}

template void rasterize_backward<float>(const float*, const float*, const float*, const float*, const float*,
                                        const int32_t*, int64_t, const BinsView&, const CompositeParams&,
                                        const float*, const int32_t*, const float*, const float*, const float*, bool,
                                        float*, float*, float*, float*, float*, int, const CompositeRecord*);
template void rasterize_backward<double>(const double*, const double*, const double*, const double*, const double*,
                                         const int32_t*, int64_t, const BinsView&, const CompositeParams&,
                                         const double*, const int32_t*, const double*, const double*, const double*,
                                         bool, double*, double*, double*, double*, double*, int, const CompositeRecord*);

}  // namespace coko::raster
