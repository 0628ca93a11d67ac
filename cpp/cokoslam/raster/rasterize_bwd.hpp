// Backward compositing op: gradients of the projected quantities from those of rgb, depth, alpha.
// Walks each chunk's entries (see rasterize_fwd.hpp) back to front from the last counted one,
// recovering T_i = T_{i+1} / (1 - alpha_i) from the final transmittance (the relative error stays
// at rounding level). For each output f (r, g, b, depth, alpha) it keeps the normalised remainder
// R_f = (sum_{j>i} w_j f_j + T_final f_bg) / T_{i+1}, where f_bg is the background for rgb, 0 else:
//   d f_out / d alpha_i = T_i (f_i - R_f),  then R_f <- alpha_i f_i + (1 - alpha_i) R_f.
// Per (tile, Gaussian) sums go to that entry's gradient slot; slots are then summed per Gaussian
// in a fixed order, so the result is deterministic without atomics.
#pragma once
#include <cstdint>

#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/composite_common.hpp"

namespace coko::raster {

template <typename scalar_t>
void rasterize_backward(const scalar_t* means2d,    // [N, 2]
                        const scalar_t* conics,     // [N, 3]
                        const scalar_t* opacities,  // [N]
                        const scalar_t* colors,     // [N, 3]
                        const scalar_t* depths,     // [N]
                        const int32_t* radii,       // [N]
                        int64_t n, const BinsView& bins, const CompositeParams& params,
                        const scalar_t* final_T,    // [H, W] from rasterize_forward
                        const int32_t* last,        // [H, W] from rasterize_forward
                        const scalar_t* v_rgb,      // [H, W, 3]
                        const scalar_t* v_depth,    // [H, W]
                        const scalar_t* v_alpha,    // [H, W]
                        bool need_geometry,         // false: v_means2d and v_conics are left at 0
                        scalar_t* v_means2d,        // [N, 2] out
                        scalar_t* v_conics,         // [N, 3] out
                        scalar_t* v_opacities,      // [N] out
                        scalar_t* v_colors,         // [N, 3] out
                        scalar_t* v_depths,         // [N] out
                        int num_threads,
                        // rasterize_forward's record of these outputs (replaces gathering), or nullptr
                        const CompositeRecord* record = nullptr);

}  // namespace coko::raster
