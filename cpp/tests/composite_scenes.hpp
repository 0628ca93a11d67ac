// Random projected scenes and kernel runners shared by the compositing tests
// (test_raster_composite.cpp, test_raster_alpha.cpp).
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <random>
#include <vector>

#include "cokoslam/raster/bin.hpp"
#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/composite_common.hpp"
#include "cokoslam/raster/rasterize_bwd.hpp"
#include "cokoslam/raster/rasterize_fwd.hpp"

namespace coko_test {

using coko::raster::CompositeParams;

struct SceneSpec {
  uint32_t seed;
  int n, width, height;
  double op_lo, op_hi;        // opacities uniform in [op_lo, op_hi], clipped to 1 (op_hi > 1: some at 1)
  double sigma_lo, sigma_hi;  // standard deviations of the 2D footprints, pixels
  double margin;              // means uniform in [-margin, W - 1 + margin] x [-margin, H - 1 + margin]
  double culled;              // fraction of Gaussians with radius 0
  double bg[3];
};

// The projected inputs of the compositing kernels, as rasterize_forward takes them.
template <typename S>
struct Scene {
  CompositeParams p;
  int64_t n;
  std::vector<S> means2d, conics, opacities, colors, depths;  // [N, 2], [N, 3], [N], [N, 3], [N]
  std::vector<int32_t> radii;                                  // [N]
};

// Footprints are 2D covariances R diag(s^2) R^T + 0.3 I (the usual eps2d), the conic their inverse
// and the radius ceil(3 sqrt(lambda_max)), as the projection makes them (docs/conventions.md).
template <typename S>
Scene<S> make_scene(const SceneSpec& spec) {
  std::mt19937 rng(spec.seed);
  std::uniform_real_distribution<double> U(0.0, 1.0);
  Scene<S> s;
  s.p = CompositeParams{spec.width, spec.height, 16, 1.0 / 255, 0.99, 1e-4, {spec.bg[0], spec.bg[1], spec.bg[2]}};
  s.n = spec.n;
  for (int g = 0; g < spec.n; ++g) {
    const double mx = -spec.margin + U(rng) * (spec.width - 1 + 2 * spec.margin);
    const double my = -spec.margin + U(rng) * (spec.height - 1 + 2 * spec.margin);
    const double th = U(rng) * 3.14159265358979;
    const double s1 = spec.sigma_lo + U(rng) * (spec.sigma_hi - spec.sigma_lo);
    const double s2 = spec.sigma_lo + U(rng) * (spec.sigma_hi - spec.sigma_lo);
    const double ct = std::cos(th), st = std::sin(th);
    const double xx = ct * ct * s1 * s1 + st * st * s2 * s2 + 0.3;
    const double xy = ct * st * (s1 * s1 - s2 * s2);
    const double yy = st * st * s1 * s1 + ct * ct * s2 * s2 + 0.3;
    const double det = xx * yy - xy * xy;
    const double mid = 0.5 * (xx + yy), lmax = mid + std::sqrt(std::max(0.0, mid * mid - det));
    s.means2d.push_back(S(mx));
    s.means2d.push_back(S(my));
    s.conics.push_back(S(yy / det));
    s.conics.push_back(S(-xy / det));
    s.conics.push_back(S(xx / det));
    s.opacities.push_back(S(std::min(1.0, spec.op_lo + U(rng) * (spec.op_hi - spec.op_lo))));
    for (int c = 0; c < 3; ++c) s.colors.push_back(S(U(rng)));
    s.depths.push_back(S(1.0 + 4.0 * U(rng)));
    s.radii.push_back(U(rng) < spec.culled ? 0 : int32_t(std::ceil(3.0 * std::sqrt(lmax))));
  }
  return s;
}

struct Bins {
  coko::raster::TileBins bins;
  coko::raster::BinsView view() const {
    return {bins.tile_offsets.data(), bins.tile_gauss.data(), bins.tile_slot.data(), bins.gauss_offsets.data(),
            int64_t(bins.tile_gauss.size())};
  }
};

template <typename S>
Bins bin(const Scene<S>& s) {
  return {coko::raster::bin_tiles(s.means2d.data(), s.conics.data(), s.opacities.data(), s.depths.data(),
                                  s.radii.data(), s.n, s.p, 1)};
}

template <typename S>
struct Image {
  std::vector<S> rgb, depth, alpha, T;  // [H, W, 3], [H, W], [H, W], [H, W]
  std::vector<int32_t> last;            // [H, W]
};

template <typename S>
Image<S> forward(const Scene<S>& s, const Bins& b, int num_threads = 1) {
  const size_t hw = size_t(s.p.width) * s.p.height;
  Image<S> im{std::vector<S>(3 * hw), std::vector<S>(hw), std::vector<S>(hw), std::vector<S>(hw),
              std::vector<int32_t>(hw)};
  coko::raster::rasterize_forward(s.means2d.data(), s.conics.data(), s.opacities.data(), s.colors.data(),
                                  s.depths.data(), s.radii.data(), s.n, b.view(), s.p, im.rgb.data(), im.depth.data(),
                                  im.alpha.data(), im.T.data(), im.last.data(), num_threads);
  return im;
}

template <typename S>
struct Grads {
  std::vector<S> means2d, conics, opacities, colors, depths;  // v_ of each input
};

template <typename S>
Grads<S> backward(const Scene<S>& s, const Bins& b, const Image<S>& im, const std::vector<S>& v_rgb,
                  const std::vector<S>& v_depth, const std::vector<S>& v_alpha, bool need_geometry = true) {
  const size_t n = size_t(s.n);
  Grads<S> g{std::vector<S>(2 * n), std::vector<S>(3 * n), std::vector<S>(n), std::vector<S>(3 * n),
             std::vector<S>(n)};
  coko::raster::rasterize_backward(s.means2d.data(), s.conics.data(), s.opacities.data(), s.colors.data(),
                                   s.depths.data(), s.radii.data(), s.n, b.view(), s.p, im.T.data(), im.last.data(),
                                   v_rgb.data(), v_depth.data(), v_alpha.data(), need_geometry, g.means2d.data(),
                                   g.conics.data(), g.opacities.data(), g.colors.data(), g.depths.data(), 1);
  return g;
}

// Runs the body with the portable build of the kernels, then with the AVX2 and the AVX-512 builds
// (those the CPU has), and restores the default.
template <typename F>
void for_each_simd_variant(F&& body) {
  using coko::raster::SimdLevel;
  const char* names[] = {"generic", "avx2", "avx512"};
  for (SimdLevel level : {SimdLevel::generic, SimdLevel::avx2, SimdLevel::avx512}) {
    coko::raster::set_simd_level(level);
    if (coko::raster::simd_level() == level) body(names[int(level)]);
  }
  coko::raster::set_simd_level(SimdLevel::avx512);
}

}  // namespace coko_test
