// Forward compositing op: front-to-back alpha blending of each tile's depth-sorted Gaussians.
// Python twin: rasterizer/_reference.py::_composite. Per pixel, for each Gaussian g of its tile
// in order, if the pixel is inside g's square and alpha >= alpha_min:
//   T_next = T (1 - alpha); if T_next <= transmittance_min the pixel stops (g is not counted);
//   else w = alpha T adds w * color, w * depth and w to rgb, depth, alpha, and T = T_next.
// rgb finally gets T * background.
// Each tile runs as chunks of pixels whose state stays in vector registers: blocks of 4x2 pixels
// (AVX2) or 4x4 (AVX-512), rows of 4 in the portable build (simd_dispatch.hpp); a chunk walks
// only the tile entries whose footprint meets it and stops when all its pixels are done.
#pragma once
#include <cstdint>

#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/composite_common.hpp"

namespace coko::raster {

template <typename scalar_t>
void rasterize_forward(const scalar_t* means2d,    // [N, 2]
                       const scalar_t* conics,     // [N, 3]
                       const scalar_t* opacities,  // [N]
                       const scalar_t* colors,     // [N, 3]
                       const scalar_t* depths,     // [N]
                       const int32_t* radii,       // [N]
                       int64_t n, const BinsView& bins, const CompositeParams& params,
                       scalar_t* out_rgb,     // [H, W, 3]
                       scalar_t* out_depth,   // [H, W] sum_i w_i z_i
                       scalar_t* out_alpha,   // [H, W] sum_i w_i
                       scalar_t* out_T,       // [H, W] final transmittance (for the backward)
                       int32_t* out_last,     // [H, W] tile-list position of the last counted Gaussian, -1: none
                       int num_threads,
                       CompositeRecord* record = nullptr);  // when given: filled for rasterize_backward

}  // namespace coko::raster
