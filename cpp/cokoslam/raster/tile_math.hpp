// Alpha evaluation and the conservative footprint bounds the native kernels use to skip work.
//
// The compositing rule (docs/conventions.md) evaluates Gaussian g at pixel (u, v) when the pixel
// lies in the square |u - mx| <= r, |v - my| <= r; there
//   sigma = 0.5 (a dx^2 + c dy^2) + b dx dy,  dx = u - mx, dy = v - my
//   alpha = min(alpha_max, o exp(-sigma)),    skipped when alpha < alpha_min.
// alpha >= alpha_min needs sigma <= log(o / alpha_min). The kernels only visit pixels inside the
// ellipse sigma <= sigma_cut, with sigma_cut a little above that bound, so every skipped pixel
// would have been skipped by the rule anyway: the bounds change speed, never the image.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>

namespace coko::raster {

// Slack added to log(o / alpha_min): 5 % in alpha, far above the rounding error of sigma.
constexpr double kSigmaSlack = 0.05;

// Ellipse level for the footprint bounds; negative when the Gaussian can never reach alpha_min.
template <typename S>
inline S sigma_cut(S opacity, double alpha_min) {
  if (!(opacity > S(0))) return S(-1);
  return std::log(opacity / S(alpha_min)) * S(1.001) + S(kSigmaSlack);
}

// Half-extents of the ellipse sigma <= cut: sqrt(2 cut Sigma2_xx), sqrt(2 cut Sigma2_yy), where
// Sigma2 = conic^-1 = [[c, -b], [-b, a]] / det_c.
template <typename S>
inline void ellipse_extent(S a, S c, S det_c, S cut, S& ext_x, S& ext_y) {
  ext_x = std::sqrt(S(2) * cut * c / det_c);
  ext_y = std::sqrt(S(2) * cut * a / det_c);
}

// Exact floor/ceil for |x| < 2^31 (callers clamp first). std::floor and std::ceil are library
// calls on baseline x86-64, which has no rounding instruction before SSE4.1.
template <typename S>
inline int floor_to_int(S x) {
  const int i = static_cast<int>(x);  // truncates toward zero
  return (S(i) > x) ? i - 1 : i;
}
template <typename S>
inline int ceil_to_int(S x) {
  const int i = static_cast<int>(x);
  return (S(i) < x) ? i + 1 : i;
}

// Integer range [lo, hi] of pixel centres within [min_f, max_f], clipped to [0, limit]. Empty
// when lo > hi. Clipping happens in floating point first so huge values cannot overflow int.
template <typename S>
inline void pixel_range(S min_f, S max_f, int limit, int& lo, int& hi) {
  lo = std::max(0, ceil_to_int(std::max(min_f, S(-1))));
  hi = std::min(limit, floor_to_int(std::min(max_f, S(limit + 1))));
}

// Where one projected Gaussian can contribute: the pixel square of the compositing rule
// intersected with the bounding box of its sigma <= cut ellipse, clipped to the image.
template <typename S>
struct Footprint {
  S mx, my;       // mean2d
  S a, b, c;      // conic
  S det_c;        // a c - b^2
  S cut;          // sigma_cut
  S dy_left;      // row offset of the ellipse's leftmost point (the rightmost is at -dy_left)
  bool bounded;   // false: ellipse bounds unusable (rounding), use the whole square
  int c0, c1;     // columns, inclusive
  int r0, r1;     // rows, inclusive
};

// Returns false when the Gaussian cannot contribute to any pixel.
template <typename S>
inline bool make_footprint(const S* mean2d, const S* conic, S opacity, int32_t radius, double alpha_min,
                           int width, int height, Footprint<S>& fp) {
  if (radius <= 0) return false;
  fp.cut = sigma_cut(opacity, alpha_min);
  if (!(fp.cut >= S(0))) return false;
  fp.mx = mean2d[0];
  fp.my = mean2d[1];
  fp.a = conic[0];
  fp.b = conic[1];
  fp.c = conic[2];
  const S r = S(radius);
  pixel_range(fp.mx - r, fp.mx + r, width - 1, fp.c0, fp.c1);
  pixel_range(fp.my - r, fp.my + r, height - 1, fp.r0, fp.r1);
  fp.det_c = fp.a * fp.c - fp.b * fp.b;
  fp.bounded = fp.det_c > S(0) && fp.a > S(0) && fp.c > S(0) && std::isfinite(fp.det_c);
  fp.dy_left = 0;
  if (fp.bounded) {
    S ext_x, ext_y;
    ellipse_extent(fp.a, fp.c, fp.det_c, fp.cut, ext_x, ext_y);
    fp.bounded = std::isfinite(ext_x) && std::isfinite(ext_y);
    if (fp.bounded) {
      int e0, e1;
      pixel_range(fp.mx - ext_x, fp.mx + ext_x, width - 1, e0, e1);
      fp.c0 = std::max(fp.c0, e0);
      fp.c1 = std::min(fp.c1, e1);
      pixel_range(fp.my - ext_y, fp.my + ext_y, height - 1, e0, e1);
      fp.r0 = std::max(fp.r0, e0);
      fp.r1 = std::min(fp.r1, e1);
      fp.dy_left = fp.b / fp.c * ext_x;
    }
  }
  return fp.c0 <= fp.c1 && fp.r0 <= fp.r1;
}

// Columns [lo, hi] covered by rows [y0, y1], for binning: a superset of the row spans the kernels
// visit (footprint_row_spans in composite_common.hpp). On row offset dy the ellipse sigma = cut
// spans dx = (-b dy -+ sqrt(2 a cut - det_c dy^2)) / a; the left boundary of a convex set is
// smallest at its leftmost point, so within a band of rows it is smallest at the band row nearest
// that point (likewise on the right).
template <typename S>
inline bool footprint_band_columns(const Footprint<S>& fp, int y0, int y1, int width, int& lo, int& hi) {
  y0 = std::max(y0, fp.r0);
  y1 = std::min(y1, fp.r1);
  if (y0 > y1) return false;
  lo = fp.c0;
  hi = fp.c1;
  if (!fp.bounded) return true;
  const S dy0 = S(y0) - fp.my, dy1 = S(y1) - fp.my;
  const S dl = std::min(std::max(fp.dy_left, dy0), dy1);
  const S dr = std::min(std::max(-fp.dy_left, dy0), dy1);
  const S disc_l = std::max(S(2) * fp.a * fp.cut - fp.det_c * dl * dl, S(0));
  const S disc_r = std::max(S(2) * fp.a * fp.cut - fp.det_c * dr * dr, S(0));
  const S flo = fp.mx + (-fp.b * dl - std::sqrt(disc_l)) / fp.a;
  const S fhi = fp.mx + (-fp.b * dr + std::sqrt(disc_r)) / fp.a;
  int l, h;
  pixel_range(flo - S(0.5), fhi + S(0.5), width - 1, l, h);  // half a pixel of extra margin
  lo = std::max(lo, l);
  hi = std::min(hi, h);
  return lo <= hi;
}

}  // namespace coko::raster
