// Camera and compositing parameters shared by the raster ops. Conventions: docs/conventions.md
// (OpenCV camera, viewmat = T_cw row-major, pixel (u, v) centred at integer coordinates).
#pragma once
#include <cstdint>

namespace coko::raster {

// Largest radius stored in the int32 `radii` output; larger footprints are clamped to it.
constexpr double kMaxRadius = 1073741824.0;  // 2^30

struct PinholeCamera {
  double viewmat[16];  // [4, 4] row-major world-to-camera T_cw
  double fx, fy, cx, cy;
  int width, height;
  double near_plane, far_plane;

  // Bounds of x/z (and y/z) used in the projection Jacobian, as in standard 3DGS: the image
  // extent plus 30 % of tan(fov/2) on each side. Off-screen centres are clamped to these
  // bounds so their (approximate, first-order) footprint does not blow up. The Python twin
  // computes the same doubles in the same order.
  double lim_x_neg() const { return (cx + 0.5) / fx + 0.3 * (0.5 * width / fx); }
  double lim_x_pos() const { return (width - 0.5 - cx) / fx + 0.3 * (0.5 * width / fx); }
  double lim_y_neg() const { return (cy + 0.5) / fy + 0.3 * (0.5 * height / fy); }
  double lim_y_pos() const { return (height - 0.5 - cy) / fy + 0.3 * (0.5 * height / fy); }
};

struct CompositeParams {
  int width, height, tile_size;
  double alpha_min;          // alphas below this are skipped
  double alpha_max;          // alphas are capped at this
  double transmittance_min;  // a pixel stops before the Gaussian that would bring T to <= this
  double background[3];
};

inline int tiles_x(const CompositeParams& p) { return (p.width + p.tile_size - 1) / p.tile_size; }
inline int tiles_y(const CompositeParams& p) { return (p.height + p.tile_size - 1) / p.tile_size; }

}  // namespace coko::raster
