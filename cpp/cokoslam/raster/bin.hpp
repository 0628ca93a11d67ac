// Tile binning op: which Gaussians each tile composites, in front-to-back order.
// Python twin: rasterizer/_reference.py::_bin_tiles (which keeps every tile of a Gaussian's
// square; the native op also drops tiles its ellipse cannot reach, see tile_math.hpp).
#pragma once
#include <cstdint>
#include <vector>

#include "cokoslam/raster/camera.hpp"

namespace coko::raster {

struct TileBins {
  // Entries of tile t are [tile_offsets[t], tile_offsets[t + 1]); within a tile they are sorted
  // by (depth, Gaussian index), so results do not depend on threads or sort stability.
  std::vector<int64_t> tile_offsets;   // [n_tiles + 1]
  std::vector<int32_t> tile_gauss;     // [n_isect] Gaussian index of each entry
  // Gradient slot of each entry. Slots are Gaussian-major: those of Gaussian g are
  // [gauss_offsets[g], gauss_offsets[g + 1]) in tile order, so a per-Gaussian sum over its
  // slots has a fixed order (deterministic backward without atomics).
  std::vector<int32_t> tile_slot;      // [n_isect]
  std::vector<int64_t> gauss_offsets;  // [N + 1]
};

template <typename scalar_t>
TileBins bin_tiles(const scalar_t* means2d,    // [N, 2]
                   const scalar_t* conics,     // [N, 3]
                   const scalar_t* opacities,  // [N]
                   const scalar_t* depths,     // [N]
                   const int32_t* radii,       // [N]
                   int64_t n, const CompositeParams& params, int num_threads);

// Indices of the entries with radii > 0, sorted by (depth, index). Exposed for unit tests.
template <typename scalar_t>
std::vector<int32_t> depth_order(const scalar_t* depths, const int32_t* radii, int64_t n);

}  // namespace coko::raster
