// The AVX-512 variants of the compositing kernels (16 pixels a chunk), built in their own file
// (composite_avx512.cpp). Call them only when simd_level() is avx512.
#pragma once
#include <cstdint>

#include "cokoslam/raster/bwd_tile.hpp"
#include "cokoslam/raster/fwd_tile.hpp"

namespace coko::raster {

void fwd_tile_avx512(int64_t t, const BinsView& bins, const Splat<float>* splats, const CompositeParams& p,
                     FwdScratch<float>& scratch, float* out_rgb, float* out_depth, float* out_alpha, float* out_T,
                     int32_t* out_last, TileRecord* rec);

template <bool GEOM>
void bwd_tile_avx512(int64_t t, const BinsView& bins, const Splat<float>* splats, const CompositeParams& p,
                     BwdScratch<float>& scratch, const float* final_T, const int32_t* last, const float* v_rgb,
                     const float* v_depth, const float* v_alpha, float* slots, const TileRecord* rec,
                     uint8_t* missing);

}  // namespace coko::raster
