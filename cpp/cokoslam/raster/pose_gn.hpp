// Gauss-Newton normal equations of the tracking residual with respect to the camera pose, in one
// pass over the image (no per-pixel Jacobian is stored).
// Python twin: rasterizer/pose_gn.py::pose_normal_equations_reference.
//
// Per pixel p (optionally every `pixel_step`-th row and column), the render's colour C, expected
// depth D and alpha A are composited exactly as rasterize_forward does (same Gaussians, same
// order, same alpha cap, skip and early stop), and their derivatives with respect to a left
// perturbation xi = (rho, phi) of the camera, X' = X + rho + phi x X for every Gaussian's
// camera-frame centre X, are accumulated through each Gaussian's 2D mean and depth. The 2D conics
// are held fixed (the footprint's rotation and rescaling with the pose is second order for
// millimetre steps). Residuals r = (C - C_gt, D - D_gt), each weighted by
//   A^alpha_power * w_channel * min(1 / huber, 1 / |r|)          (IRLS weights of a Huber loss / huber)
// so that far from the optimum the step follows w_color * L1(colour) + (1 - w_color) * L1(depth),
// the tracking loss. Depth residuals count only where D_gt > 0 and |r| < depth_outlier; colour
// residuals everywhere, or only where D_gt > 0 with color_needs_depth.
// Outputs: H = sum W J^T J (6 x 6, row-major), g = sum W J^T r (6), cost = sum w_channel * rho_huber(r) / huber * A^p,
// count = number of residuals used. The solve happens in Python.
#pragma once
#include <cstdint>

#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/composite_common.hpp"

namespace coko::raster {

struct PoseGNParams {
  double fx, fy;
  double w_color, w_depth;          // channel weights (the tracking loss's w and 1 - w)
  double huber_color, huber_depth;  // Huber thresholds (colour in [0, 1] units, depth in metres)
  double depth_outlier;             // depth residuals at or above this are ignored (metres)
  double alpha_power;               // per-pixel weight A^alpha_power
  bool color_needs_depth;           // colour residuals only where the measured depth is valid
  int pixel_step;                   // use pixels (u, v) with u % step == 0 and v % step == 0
};

template <typename scalar_t>
void pose_normal_equations(const scalar_t* means_cam,  // [N, 3] camera-frame centres
                           const scalar_t* means2d,    // [N, 2]
                           const scalar_t* conics,     // [N, 3]
                           const scalar_t* opacities,  // [N]
                           const scalar_t* colors,     // [N, 3]
                           const scalar_t* depths,     // [N]
                           const int32_t* radii,       // [N]
                           int64_t n, const BinsView& bins, const CompositeParams& params,
                           const scalar_t* gt_rgb,     // [H, W, 3] in [0, 1]
                           const scalar_t* gt_depth,   // [H, W] metres, 0 = invalid
                           const PoseGNParams& gn,
                           double* out_H,              // [36]
                           double* out_g,              // [6]
                           double* out_cost,           // [1]
                           int64_t* out_count,         // [1]
                           int num_threads);

}  // namespace coko::raster
