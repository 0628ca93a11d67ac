// The shared per-pixel alpha (cokoslam/raster/composite_alpha.hpp) and the kernels that use it:
// replaying each pixel's tile list through AlphaRule reproduces the forward's final transmittance
// and last contributor bit for bit (with fused multiply-adds for the AVX2 variant, without for the
// portable one), and the backward counts exactly the forward's contributors.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include "cokoslam/raster/composite_alpha.hpp"
#include "cokoslam/raster/tile_math.hpp"
#include "composite_scenes.hpp"

using coko::raster::AlphaRule;
using coko::raster::CompositeParams;
using coko::raster::PixelAlpha;
using coko_test::Bins;
using coko_test::Image;
using coko_test::Scene;
using coko_test::SceneSpec;

namespace {

// One pixel's contributors, front to back, as the rule decides them through the shared helper.
template <typename S>
struct Replay {
  S T = S(1);
  int32_t last = -1;              // tile-list position of the last counted entry
  std::vector<int32_t> gauss;     // counted Gaussians
  std::vector<S> weights;         // their alpha T
  bool stopped = false;
};

template <typename S>
Replay<S> replay_pixel(const Scene<S>& s, const Bins& b, int u, int v, bool fused = false) {
  const CompositeParams& p = s.p;
  const AlphaRule<S> rule(p);
  const int t = (v / p.tile_size) * coko::raster::tiles_x(p) + u / p.tile_size;
  const int64_t first = b.bins.tile_offsets[t];
  Replay<S> r;
  for (int64_t k = first; k < b.bins.tile_offsets[t + 1]; ++k) {
    const int32_t g = b.bins.tile_gauss[k];
    // The rule's square, rounded as the kernels round it (tile_math.hpp).
    const S mx = s.means2d[2 * g], my = s.means2d[2 * g + 1], rad = S(s.radii[g]);
    int c0, c1, r0, r1;
    coko::raster::pixel_range(mx - rad, mx + rad, p.width - 1, c0, c1);
    coko::raster::pixel_range(my - rad, my + rad, p.height - 1, r0, r1);
    if (u < c0 || u > c1 || v < r0 || v > r1) continue;
    const S ca = s.conics[3 * g], cb = s.conics[3 * g + 1], cc = s.conics[3 * g + 2], o = s.opacities[g];
    const PixelAlpha<S, 1> a = fused ? rule.template eval<1, true>(ca, cb, cc, o, S(u) - mx, S(v) - my)
                                     : rule.template eval<1, false>(ca, cb, cc, o, S(u) - mx, S(v) - my);
    if (!rule.counts(a.alpha)) continue;
    const S t_next = rule.next_T(r.T, a.alpha);
    if (rule.stops(t_next)) {
      r.stopped = true;
      break;
    }
    r.gauss.push_back(g);
    r.weights.push_back(a.alpha * r.T);
    r.T = t_next;
    r.last = int32_t(k - first);
  }
  return r;
}

const SceneSpec kScenes[] = {
    {31, 150, 45, 37, 0.05, 1.3, 0.6, 4.0, 6.0, 0.1, {0.2, 0.4, 0.6}},   // mixed, some capped
    {32, 700, 32, 32, 0.06, 0.14, 4.0, 8.0, 2.0, 0.0, {0.0, 0.0, 0.0}},  // deep: several batches per tile
    {33, 300, 40, 24, 0.95, 1.3, 1.5, 4.0, 4.0, 0.05, {1.0, 0.5, 0.0}},   // opaque: early stops
};

template <typename S>
void expect_forward_replays(const SceneSpec& spec, const std::string& what, bool fused = false) {
  SCOPED_TRACE(what);
  const Scene<S> s = coko_test::make_scene<S>(spec);
  const Bins b = coko_test::bin(s);
  const Image<S> im = coko_test::forward(s, b, 2);
  int stopped = 0;
  for (int v = 0; v < s.p.height; ++v) {
    for (int u = 0; u < s.p.width; ++u) {
      const size_t pix = size_t(v) * s.p.width + u;
      const Replay<S> r = replay_pixel(s, b, u, v, fused);
      stopped += r.stopped;
      // Bit for bit: the forward's T is the running product of the helper's (1 - alpha).
      ASSERT_EQ(im.T[pix], r.T) << "pixel (" << u << ", " << v << ")";
      ASSERT_EQ(im.last[pix], r.last) << "pixel (" << u << ", " << v << ")";
    }
  }
  if (spec.op_lo >= 0.9 || spec.n >= 700) EXPECT_GT(stopped, 100);
}

// The backward's contributors at one pixel: with a cotangent of 1 on that pixel's red channel and
// 0 elsewhere, v_colors[g][0] is the weight the backward gives Gaussian g there (exactly 0 when
// it skips g). They must be the forward's (the replay's), with the same weights up to the
// rounding of the backward's T recovery.
template <typename S>
void expect_backward_counts_forward_contributors(const SceneSpec& spec, double rel, const std::string& what,
                                                 bool fused = false) {
  SCOPED_TRACE(what);
  const Scene<S> s = coko_test::make_scene<S>(spec);
  const Bins b = coko_test::bin(s);
  const Image<S> im = coko_test::forward(s, b);
  const size_t hw = size_t(s.p.width) * s.p.height;
  std::vector<S> v_rgb(3 * hw, S(0)), v_depth(hw, S(0)), v_alpha(hw, S(0));
  // Every 4th pixel of every 3rd row (shifted row to row) keeps the test fast and still meets
  // every lane position of the 4- and 8-wide chunks.
  for (int v = 0; v < s.p.height; v += 3) {
    for (int u = (v / 3) % 4; u < s.p.width; u += 4) {
      const size_t pix = size_t(v) * s.p.width + u;
      const Replay<S> r = replay_pixel(s, b, u, v, fused);
      v_rgb[3 * pix] = S(1);
      const coko_test::Grads<S> g = coko_test::backward(s, b, im, v_rgb, v_depth, v_alpha, false);
      v_rgb[3 * pix] = S(0);
      std::vector<S> expected(s.n, S(0));
      for (size_t i = 0; i < r.gauss.size(); ++i) expected[r.gauss[i]] = r.weights[i];
      for (int64_t k = 0; k < s.n; ++k) {
        const S got = g.colors[3 * k];
        ASSERT_EQ(got != S(0), expected[k] != S(0)) << "Gaussian " << k << " at pixel (" << u << ", " << v << ")";
        ASSERT_NEAR(got, expected[k], rel * expected[k]) << "Gaussian " << k << " at pixel (" << u << ", " << v << ")";
        EXPECT_EQ(g.colors[3 * k + 1], S(0));
      }
    }
  }
}

}  // namespace

TEST(RasterAlpha, ForwardTransmittanceIsTheProductOfTheSharedAlphas) {
  for (const SceneSpec& spec : kScenes) {
    const std::string name = "seed " + std::to_string(spec.seed);
    coko_test::for_each_simd_variant([&](const char* variant) {
      expect_forward_replays<float>(spec, name + " float " + variant, std::string(variant) != "generic");
    });
    expect_forward_replays<double>(spec, name + " double");
  }
}

TEST(RasterAlpha, BackwardCountsExactlyTheForwardsContributors) {
  for (const SceneSpec& spec : {kScenes[0], kScenes[2]}) {
    const std::string name = "seed " + std::to_string(spec.seed);
    coko_test::for_each_simd_variant([&](const char* variant) {
      expect_backward_counts_forward_contributors<float>(spec, 1e-4, name + " float " + variant,
                                                         std::string(variant) != "generic");
    });
    expect_backward_counts_forward_contributors<double>(spec, 1e-11, name + " double");
  }
}

// The helper is the documented formula: sigma = 0.5 (a dx^2 + c dy^2) + b dx dy, alpha =
// min(alpha_max, o exp(-sigma)); the float lanes give the bits of the scalar version.
TEST(RasterAlpha, HelperIsTheDocumentedFormula) {
  const CompositeParams p{8, 8, 16, 1.0 / 255, 0.99, 1e-4, {0, 0, 0}};
  const AlphaRule<double> rd(p);
  const PixelAlpha<double, 1> a = rd.eval<1>(0.5, 0.1, 0.25, 0.8, 1.5, -2.0);
  const double sigma = 0.5 * (0.5 * 2.25 + 0.25 * 4.0) + 0.1 * 1.5 * -2.0;
  EXPECT_DOUBLE_EQ(a.gauss, std::exp(-sigma));
  EXPECT_DOUBLE_EQ(a.alpha, 0.8 * std::exp(-sigma));
  const PixelAlpha<double, 1> capped = rd.eval<1>(0.5, 0.0, 0.5, 1.0, 0.0, 0.0);
  EXPECT_EQ(capped.og, 1.0);
  EXPECT_EQ(capped.alpha, 0.99);
  EXPECT_TRUE(rd.counts(1.0 / 255));
  EXPECT_FALSE(rd.counts(std::nextafter(1.0 / 255, 0.0)));
  EXPECT_TRUE(rd.stops(1e-4));
  EXPECT_FALSE(rd.stops(std::nextafter(1e-4, 1.0)));

  const AlphaRule<float> rf(p);
  EXPECT_EQ(rf.alpha_min, float(1.0 / 255));
  using LN = coko::raster::Lanes<float, 4>;
  LN::V dx;
  for (int l = 0; l < 4; ++l) dx[l] = 0.37f * float(l) - 1.1f;
  const PixelAlpha<float, 4> lanes = rf.eval<4>(0.9f, -0.2f, 0.4f, 0.995f, dx, 0.6f);
  for (int l = 0; l < 4; ++l) {
    const PixelAlpha<float, 1> one = rf.eval<1>(0.9f, -0.2f, 0.4f, 0.995f, dx[l], 0.6f);
    EXPECT_EQ(lanes.alpha[l], one.alpha);
    EXPECT_EQ(lanes.og[l], one.og);
    const double ref = 0.995 * std::exp(-(0.5 * (0.9 * dx[l] * dx[l] + 0.4 * 0.36) - 0.2 * dx[l] * 0.6));
    EXPECT_NEAR(one.og, ref, 4e-7);
  }
}
