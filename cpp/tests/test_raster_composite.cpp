// Compositing kernels (cokoslam/raster/rasterize_fwd.hpp, rasterize_bwd.hpp) against the rule of
// docs/conventions.md written plainly, and the backward against finite differences of the forward.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include "composite_scenes.hpp"

using coko_test::Bins;
using coko_test::Image;
using coko_test::Scene;
using coko_test::SceneSpec;

namespace {

struct RefImage {
  std::vector<double> rgb, depth, alpha, T;
  std::vector<int32_t> last_gauss;  // Gaussian index of the last one counted, -1: none
  int stopped = 0, capped = 0;      // pixels that stopped early; evaluations at the cap
};

// The documented rule, per pixel, over all Gaussians sorted by (depth, index), in double.
template <typename S>
RefImage reference_composite(const Scene<S>& s) {
  const int W = s.p.width, H = s.p.height;
  std::vector<int32_t> order;
  for (int32_t g = 0; g < int32_t(s.n); ++g)
    if (s.radii[g] > 0) order.push_back(g);
  std::sort(order.begin(), order.end(), [&](int32_t i, int32_t j) {
    return s.depths[i] < s.depths[j] || (s.depths[i] == s.depths[j] && i < j);
  });
  RefImage out;
  out.rgb.assign(size_t(3) * W * H, 0.0);
  out.depth.assign(size_t(W) * H, 0.0);
  out.alpha.assign(size_t(W) * H, 0.0);
  out.T.assign(size_t(W) * H, 1.0);
  out.last_gauss.assign(size_t(W) * H, -1);
  for (int v = 0; v < H; ++v) {
    for (int u = 0; u < W; ++u) {
      const size_t pix = size_t(v) * W + u;
      double T = 1.0, rgb[3] = {0, 0, 0}, depth = 0, alpha_sum = 0;
      for (const int32_t g : order) {
        const double mx = s.means2d[2 * g], my = s.means2d[2 * g + 1], r = s.radii[g];
        if (std::abs(u - mx) > r || std::abs(v - my) > r) continue;
        const double a = s.conics[3 * g], b = s.conics[3 * g + 1], c = s.conics[3 * g + 2];
        const double dx = u - mx, dy = v - my;
        const double sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy;
        const double og = double(s.opacities[g]) * std::exp(-sigma);
        out.capped += og >= s.p.alpha_max;
        const double alpha = std::min(s.p.alpha_max, og);
        if (alpha < s.p.alpha_min) continue;
        const double t_next = T * (1.0 - alpha);
        if (t_next <= s.p.transmittance_min) {
          ++out.stopped;
          break;
        }
        const double w = alpha * T;
        for (int k = 0; k < 3; ++k) rgb[k] += w * double(s.colors[3 * g + k]);
        depth += w * double(s.depths[g]);
        alpha_sum += w;
        T = t_next;
        out.last_gauss[pix] = g;
      }
      for (int k = 0; k < 3; ++k) out.rgb[3 * pix + k] = rgb[k] + T * s.p.background[k];
      out.depth[pix] = depth;
      out.alpha[pix] = alpha_sum;
      out.T[pix] = T;
    }
  }
  return out;
}

template <typename S>
int max_tile_entries(const Bins& b) {
  int m = 0;
  for (size_t t = 0; t + 1 < b.bins.tile_offsets.size(); ++t)
    m = std::max(m, int(b.bins.tile_offsets[t + 1] - b.bins.tile_offsets[t]));
  return m;
}

// Scenes: mixed opacities (some at the cap) with a background; a deep stack of faint wide
// Gaussians (tiles of more than one 256-entry batch); opaque ones (early stops).
const SceneSpec kMixed{11, 160, 45, 37, 0.05, 1.3, 0.6, 4.0, 6.0, 0.1, {0.2, 0.4, 0.6}};
const SceneSpec kDeep{12, 700, 32, 32, 0.06, 0.14, 4.0, 8.0, 2.0, 0.0, {0.0, 0.0, 0.0}};
const SceneSpec kOpaque{13, 300, 40, 24, 0.95, 1.3, 1.5, 4.0, 4.0, 0.05, {1.0, 0.5, 0.0}};

template <typename S>
void expect_forward_matches_reference(const SceneSpec& spec, double tol, const std::string& what) {
  SCOPED_TRACE(what);
  const Scene<S> s = coko_test::make_scene<S>(spec);
  const Bins b = coko_test::bin(s);
  const Image<S> im = coko_test::forward(s, b);
  const RefImage ref = reference_composite(s);
  const int W = s.p.width, H = s.p.height;
  for (size_t pix = 0; pix < size_t(W) * H; ++pix) {
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(im.rgb[3 * pix + k], ref.rgb[3 * pix + k], tol) << "pixel " << pix;
    EXPECT_NEAR(im.depth[pix], ref.depth[pix], 5 * tol) << "pixel " << pix;  // depths up to 5
    EXPECT_NEAR(im.alpha[pix], ref.alpha[pix], tol) << "pixel " << pix;
    EXPECT_NEAR(im.T[pix], ref.T[pix], tol) << "pixel " << pix;
    // The kernel reports the tile-list position of the last Gaussian counted.
    const int t = (int(pix) / W / s.p.tile_size) * coko::raster::tiles_x(s.p) + (int(pix) % W) / s.p.tile_size;
    const int32_t last = im.last[pix];
    const int32_t g = last < 0 ? -1 : b.bins.tile_gauss[b.bins.tile_offsets[t] + last];
    EXPECT_EQ(g, ref.last_gauss[pix]) << "pixel " << pix;
    if (::testing::Test::HasFailure()) return;  // one pixel's report is enough
  }
}

template <typename S>
void forward_matches_reference(double tol) {
  // The scenes reach what they are meant to (in the reference).
  const Scene<S> deep = coko_test::make_scene<S>(kDeep);
  EXPECT_GT(max_tile_entries<S>(coko_test::bin(deep)), 300);
  EXPECT_GT(reference_composite(deep).stopped, 0);
  EXPECT_GT(reference_composite(coko_test::make_scene<S>(kMixed)).capped, 0);
  EXPECT_GT(reference_composite(coko_test::make_scene<S>(kOpaque)).stopped, 100);
  for (const SceneSpec* spec : {&kMixed, &kDeep, &kOpaque}) {
    const std::string name = "seed " + std::to_string(spec->seed);
    if constexpr (sizeof(S) == 4) {
      coko_test::for_each_simd_variant(
          [&](const char* variant) { expect_forward_matches_reference<S>(*spec, tol, name + " " + variant); });
    } else {
      expect_forward_matches_reference<S>(*spec, tol, name);
    }
  }
}

}  // namespace

TEST(RasterComposite, ForwardMatchesReferenceFloat) { forward_matches_reference<float>(5e-6); }

TEST(RasterComposite, ForwardMatchesReferenceDouble) { forward_matches_reference<double>(1e-13); }

TEST(RasterComposite, ForwardOfEmptyTilesIsTheBackground) {
  SceneSpec spec = kMixed;
  spec.culled = 1.0;  // every radius 0
  const Scene<double> s = coko_test::make_scene<double>(spec);
  const Image<double> im = coko_test::forward(s, coko_test::bin(s));
  for (size_t pix = 0; pix < im.T.size(); ++pix) {
    EXPECT_EQ(im.T[pix], 1.0);
    EXPECT_EQ(im.last[pix], -1);
    EXPECT_EQ(im.alpha[pix], 0.0);
    for (int k = 0; k < 3; ++k) EXPECT_EQ(im.rgb[3 * pix + k], s.p.background[k]);
  }
}

// Backward against central differences of the forward, in double, for every input the kernel
// differentiates: L = <v_rgb, rgb> + <v_depth, depth> + <v_alpha, alpha> with random cotangents.
// Opacities stay below the cap (whose gradient is cut on purpose) and the scene away from
// ties in depth.
TEST(RasterComposite, BackwardMatchesFiniteDifferences) {
  const SceneSpec spec{21, 24, 26, 21, 0.1, 0.8, 1.0, 3.5, 3.0, 0.0, {0.3, 0.1, 0.7}};
  Scene<double> s = coko_test::make_scene<double>(spec);
  const size_t hw = size_t(s.p.width) * s.p.height;
  std::mt19937 rng(99);
  std::normal_distribution<double> N01;
  std::vector<double> v_rgb(3 * hw), v_depth(hw), v_alpha(hw);
  for (double& x : v_rgb) x = N01(rng);
  for (double& x : v_depth) x = N01(rng);
  for (double& x : v_alpha) x = N01(rng);
  auto loss = [&](const Scene<double>& sc) {
    const Image<double> im = coko_test::forward(sc, coko_test::bin(sc));
    double l = 0;
    for (size_t i = 0; i < 3 * hw; ++i) l += v_rgb[i] * im.rgb[i];
    for (size_t i = 0; i < hw; ++i) l += v_depth[i] * im.depth[i] + v_alpha[i] * im.alpha[i];
    return l;
  };
  const Bins b = coko_test::bin(s);
  const Image<double> im = coko_test::forward(s, b);
  const coko_test::Grads<double> g = coko_test::backward(s, b, im, v_rgb, v_depth, v_alpha);

  struct Param {
    const char* name;
    std::vector<double> Scene<double>::*field;
    const std::vector<double> coko_test::Grads<double>::*grad;
    int dim;
  };
  const Param params[] = {{"means2d", &Scene<double>::means2d, &coko_test::Grads<double>::means2d, 2},
                          {"conics", &Scene<double>::conics, &coko_test::Grads<double>::conics, 3},
                          {"opacities", &Scene<double>::opacities, &coko_test::Grads<double>::opacities, 1},
                          {"colors", &Scene<double>::colors, &coko_test::Grads<double>::colors, 3},
                          {"depths", &Scene<double>::depths, &coko_test::Grads<double>::depths, 1}};
  const double h = 1e-6;
  int nonzero = 0;
  for (const Param& q : params) {
    for (size_t i = 0; i < (s.*q.field).size(); ++i) {
      double& x = (s.*q.field)[i];
      const double x0 = x;
      x = x0 + h;
      const double lp = loss(s);
      x = x0 - h;
      const double lm = loss(s);
      x = x0;
      const double fd = (lp - lm) / (2 * h);
      const double an = (g.*q.grad)[i];
      EXPECT_NEAR(an, fd, 1e-6 * (1 + std::abs(fd))) << q.name << "[" << i << "]";
      nonzero += std::abs(an) > 1e-3;
    }
  }
  EXPECT_GT(nonzero, 150);  // of 240: most Gaussians are seen

  // Without the geometric gradients the others are unchanged, bit for bit.
  const coko_test::Grads<double> g2 = coko_test::backward(s, b, im, v_rgb, v_depth, v_alpha, false);
  EXPECT_EQ(g2.opacities, g.opacities);
  EXPECT_EQ(g2.colors, g.colors);
  EXPECT_EQ(g2.depths, g.depths);
  for (double x : g2.means2d) EXPECT_EQ(x, 0.0);
  for (double x : g2.conics) EXPECT_EQ(x, 0.0);
}
