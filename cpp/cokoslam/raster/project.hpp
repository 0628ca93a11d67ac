// Projection op: 3D Gaussians -> screen-space means, conics, depths and radii (EWA splatting).
// Per-Gaussian math: project_math.hpp. Python twin: rasterizer/_reference.py::_project.
#pragma once
#include <cstdint>

#include "cokoslam/raster/camera.hpp"

namespace coko::raster {

template <typename scalar_t>
void project_forward(const scalar_t* means,   // [N, 3] world frame
                     const scalar_t* quats,   // [N, 4] wxyz, any norm
                     const scalar_t* scales,  // [N, 3] linear
                     int64_t n, const PinholeCamera& cam, double eps2d,
                     scalar_t* means2d,  // [N, 2] out, pixels
                     scalar_t* conics,   // [N, 3] out, (a, b, c) of the inverse 2D covariance
                     scalar_t* depths,   // [N] out, camera-frame z
                     int32_t* radii,     // [N] out, 0 = culled
                     int num_threads);

// Gradients of the three inputs from those of the projected quantities; culled Gaussians get 0.
template <typename scalar_t>
void project_backward(const scalar_t* means,      // [N, 3]
                      const scalar_t* quats,      // [N, 4]
                      const scalar_t* scales,     // [N, 3]
                      const int32_t* radii,       // [N] from project_forward
                      const scalar_t* v_means2d,  // [N, 2]
                      const scalar_t* v_conics,   // [N, 3]
                      const scalar_t* v_depths,   // [N]
                      int64_t n, const PinholeCamera& cam, double eps2d,
                      scalar_t* v_means,   // [N, 3] out
                      scalar_t* v_quats,   // [N, 4] out
                      scalar_t* v_scales,  // [N, 3] out
                      int num_threads);

}  // namespace coko::raster
