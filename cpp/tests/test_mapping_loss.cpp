#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "cokoslam/loss/mapping_loss.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"

namespace cl = coko::loss;

namespace {

struct Images {
  int64_t h, w;
  std::vector<double> rgb, depth, rgb_gt, depth_gt;
};

Images random_images(int64_t h, int64_t w, unsigned seed, double invalid_fraction = 0.2) {
  std::mt19937 gen(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Images im{h, w, {}, {}, {}, {}};
  for (int64_t i = 0; i < h * w * 3; ++i) im.rgb.push_back(u(gen)), im.rgb_gt.push_back(u(gen));
  for (int64_t i = 0; i < h * w; ++i) {
    im.depth.push_back(0.5 + 3 * u(gen));
    im.depth_gt.push_back(u(gen) < invalid_fraction ? 0.0 : 0.5 + 3 * u(gen));
  }
  return im;
}

// The plain definition: 2D 11x11 window with zero padding, everything in double.
double reference_loss(const Images& im, const cl::MappingLossWeights& wt) {
  double g[cl::kSsimWindow];
  cl::ssim_window(g);
  const int r = cl::kSsimWindow / 2;
  const int64_t h = im.h, w = im.w;
  double ssim_sum = 0;
  for (int c = 0; c < 3; ++c)
    for (int64_t y = 0; y < h; ++y)
      for (int64_t x = 0; x < w; ++x) {
        double mx = 0, my = 0, exx = 0, eyy = 0, exy = 0;
        for (int dy = -r; dy <= r; ++dy)
          for (int dx = -r; dx <= r; ++dx) {
            const int64_t yy = y + dy, xx = x + dx;
            if (yy < 0 || yy >= h || xx < 0 || xx >= w) continue;
            const double k = g[dy + r] * g[dx + r];
            const double a = im.rgb[(yy * w + xx) * 3 + c], b = im.rgb_gt[(yy * w + xx) * 3 + c];
            mx += k * a, my += k * b, exx += k * a * a, eyy += k * b * b, exy += k * a * b;
          }
        const double sxx = exx - mx * mx, syy = eyy - my * my, sxy = exy - mx * my;
        ssim_sum += (2 * mx * my + cl::kSsimC1) / (mx * mx + my * my + cl::kSsimC1) * (2 * sxy + cl::kSsimC2) /
                    (sxx + syy + cl::kSsimC2);
      }
  int64_t n = 0;
  double l1c = 0, l1d = 0;
  for (int64_t p = 0; p < h * w; ++p) {
    if (!(im.depth_gt[p] > 0)) continue;
    ++n;
    for (int c = 0; c < 3; ++c) l1c += std::fabs(im.rgb[3 * p + c] - im.rgb_gt[3 * p + c]);
    l1d += std::fabs(im.depth[p] - im.depth_gt[p]);
  }
  const double nn = double(std::max<int64_t>(n, 1));
  const double ssim = ssim_sum / double(3 * h * w);
  const double color = (1 - wt.rho) * l1c / (3 * nn) + (wt.rho > 0 ? wt.rho * (1 - ssim) : 0.0);
  return wt.lambda_c * color + wt.lambda_d * l1d / nn;
}

double native_loss(const Images& im, const cl::MappingLossWeights& wt, std::vector<double>* g_rgb = nullptr,
                   std::vector<double>* g_depth = nullptr, int threads = 1) {
  if (g_rgb) g_rgb->assign(im.rgb.size(), -1.0), g_depth->assign(im.depth.size(), -1.0);
  return cl::mapping_loss(im.rgb.data(), im.depth.data(), im.rgb_gt.data(), im.depth_gt.data(), im.h, im.w, wt,
                          g_rgb ? g_rgb->data() : nullptr, g_depth ? g_depth->data() : nullptr, threads)
      .loss;
}

}  // namespace

TEST(MappingLoss, WindowSumsToOneAndIsSymmetric) {
  double g[cl::kSsimWindow];
  cl::ssim_window(g);
  double sum = 0;
  for (int i = 0; i < cl::kSsimWindow; ++i) sum += g[i];
  EXPECT_NEAR(sum, 1.0, 1e-15);
  for (int i = 0; i < cl::kSsimWindow; ++i) EXPECT_DOUBLE_EQ(g[i], g[cl::kSsimWindow - 1 - i]);
}

TEST(MappingLoss, ValueMatchesThe2DWindowDefinition) {
  const cl::MappingLossWeights wt{0.2, 0.9, 0.7};
  for (auto [h, w] : {std::pair<int64_t, int64_t>{23, 37}, {6, 4}, {1, 1}, {16, 16}, {12, 30}}) {
    const Images im = random_images(h, w, unsigned(h * 100 + w));
    EXPECT_NEAR(native_loss(im, wt), reference_loss(im, wt), 1e-12) << h << "x" << w;
  }
}

TEST(MappingLoss, NoSsimWhenRhoIsZero) {
  const Images im = random_images(9, 14, 3);
  const cl::MappingLossWeights wt{0.0, 1.3, 0.4};
  const auto v = cl::mapping_loss<double>(im.rgb.data(), im.depth.data(), im.rgb_gt.data(), im.depth_gt.data(), im.h, im.w,
                                  wt, nullptr, nullptr, 1);
  EXPECT_TRUE(std::isnan(v.ssim));
  EXPECT_NEAR(v.loss, reference_loss(im, wt), 1e-13);
}

TEST(MappingLoss, GradientMatchesCentralDifferences) {
  for (const double rho : {0.0, 0.2}) {
    const cl::MappingLossWeights wt{rho, 0.9, 0.7};
    Images im = random_images(13, 17, 11);
    std::vector<double> g_rgb, g_depth;
    native_loss(im, wt, &g_rgb, &g_depth);
    const double eps = 1e-6;
    for (size_t i = 0; i < im.rgb.size(); ++i) {
      const double v = im.rgb[i];
      im.rgb[i] = v + eps;
      const double up = native_loss(im, wt);
      im.rgb[i] = v - eps;
      const double down = native_loss(im, wt);
      im.rgb[i] = v;
      EXPECT_NEAR(g_rgb[i], (up - down) / (2 * eps), 1e-8) << "rgb " << i << " rho " << rho;
    }
    for (size_t i = 0; i < im.depth.size(); ++i) {
      const double v = im.depth[i];
      im.depth[i] = v + eps;
      const double up = native_loss(im, wt);
      im.depth[i] = v - eps;
      const double down = native_loss(im, wt);
      im.depth[i] = v;
      EXPECT_NEAR(g_depth[i], (up - down) / (2 * eps), 1e-8) << "depth " << i;
    }
  }
}

TEST(MappingLoss, SignIsZeroAtZeroAndInvalidPixelsGetOnlySsim) {
  Images im = random_images(8, 8, 5, 0.0);
  im.rgb = im.rgb_gt;      // |rgb - rgb_gt| = 0 everywhere
  im.depth = im.depth_gt;  // |depth - depth_gt| = 0 everywhere
  std::vector<double> g_rgb, g_depth;
  native_loss(im, {0.0, 1.0, 1.0}, &g_rgb, &g_depth);
  for (double v : g_rgb) EXPECT_EQ(v, 0.0);
  for (double v : g_depth) EXPECT_EQ(v, 0.0);
  // SSIM is at its maximum (1) for identical images: its gradient vanishes too.
  native_loss(im, {0.5, 1.0, 1.0}, &g_rgb, &g_depth);
  for (double v : g_rgb) EXPECT_NEAR(v, 0.0, 1e-12);
}

TEST(MappingLoss, ThreadCountDoesNotChangeTheBits) {
  const Images im = random_images(150, 90, 21);
  const cl::MappingLossWeights wt{0.2, 0.9, 0.7};
  std::vector<double> g1, d1, g3, d3;
  const double v1 = native_loss(im, wt, &g1, &d1, 1);
  const double v3 = native_loss(im, wt, &g3, &d3, 3);
  EXPECT_EQ(v1, v3);
  EXPECT_EQ(g1, g3);
  EXPECT_EQ(d1, d3);
}

TEST(MappingLoss, FloatAgreesWithDouble) {
  const Images im = random_images(31, 45, 8);
  const cl::MappingLossWeights wt{0.2, 0.9, 0.7};
  std::vector<float> rgb(im.rgb.begin(), im.rgb.end()), gt(im.rgb_gt.begin(), im.rgb_gt.end());
  std::vector<float> d(im.depth.begin(), im.depth.end()), dg(im.depth_gt.begin(), im.depth_gt.end());
  // Compare against double on the float-rounded inputs.
  Images imf{im.h, im.w, {rgb.begin(), rgb.end()}, {d.begin(), d.end()}, {gt.begin(), gt.end()}, {dg.begin(), dg.end()}};
  std::vector<double> g64, d64;
  const double v64 = native_loss(imf, wt, &g64, &d64);
  std::vector<float> g32(rgb.size()), d32(d.size());
  const double v32 =
      cl::mapping_loss(rgb.data(), d.data(), gt.data(), dg.data(), im.h, im.w, wt, g32.data(), d32.data(), 1).loss;
  EXPECT_NEAR(v32, v64, 1e-6 * std::fabs(v64));
  double gmax = 0;
  for (double v : g64) gmax = std::max(gmax, std::fabs(v));
  for (size_t i = 0; i < g32.size(); ++i) EXPECT_NEAR(g32[i], g64[i], 1e-4 * gmax) << i;
  for (size_t i = 0; i < d32.size(); ++i) EXPECT_NEAR(d32[i], d64[i], 1e-6 * std::fabs(d64[i]) + 1e-12) << i;
}

TEST(MappingLoss, PortableAndAvx2KernelsGiveTheSameBits) {
  const Images im = random_images(37, 53, 17);
  const cl::MappingLossWeights wt{0.2, 0.9, 0.7};
  std::vector<float> rgb(im.rgb.begin(), im.rgb.end()), gt(im.rgb_gt.begin(), im.rgb_gt.end());
  std::vector<float> d(im.depth.begin(), im.depth.end()), dg(im.depth_gt.begin(), im.depth_gt.end());
  std::vector<float> g_simd(rgb.size()), d_simd(d.size()), g_port(rgb.size()), d_port(d.size());
  std::vector<double> g64_simd, d64_simd, g64_port, d64_port;
  const double v_simd = cl::mapping_loss(rgb.data(), d.data(), gt.data(), dg.data(), im.h, im.w, wt, g_simd.data(),
                                         d_simd.data(), 1).loss;
  const double v64_simd = native_loss(im, wt, &g64_simd, &d64_simd);
  coko::raster::set_simd_enabled(false);
  const double v_port = cl::mapping_loss(rgb.data(), d.data(), gt.data(), dg.data(), im.h, im.w, wt, g_port.data(),
                                         d_port.data(), 1).loss;
  const double v64_port = native_loss(im, wt, &g64_port, &d64_port);
  coko::raster::set_simd_enabled(true);
  EXPECT_EQ(v_simd, v_port);
  EXPECT_EQ(g_simd, g_port);
  EXPECT_EQ(d_simd, d_port);
  EXPECT_EQ(v64_simd, v64_port);
  EXPECT_EQ(g64_simd, g64_port);
  EXPECT_EQ(d64_simd, d64_port);
}
