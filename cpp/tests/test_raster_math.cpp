// Small numerical helpers of the compositing kernels (cokoslam/raster/tile_math.hpp).
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wpsabi"  // 32-byte lane vectors in a portable build
#endif
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "cokoslam/core/quaternion.hpp"
#include "cokoslam/raster/composite_common.hpp"
#include "cokoslam/raster/lanes.hpp"
#include "cokoslam/raster/tile_math.hpp"

using namespace coko::raster;

TEST(RasterMath, FastExpIsAccurateAndTheSameInEveryLane) {
  using V = Lanes<float, 8>::V;
  double worst = 0;
  for (int i = 0; i <= 200000; ++i) {
    const float x = -87.0f * float(i) / 200000.0f;
    const double exact = std::exp(double(x));
    const float scalar = exp_neg_lanes<float, 1>(x);
    worst = std::max(worst, std::abs(double(scalar) - exact) / exact);
    const V lanes = exp_neg_lanes<float, 8>(V{} + x);
    for (int l = 0; l < 8; ++l) ASSERT_EQ(lanes[l], scalar);
  }
  EXPECT_LT(worst, 3e-7);  // about 2 ulp
  const auto exp1 = [](float x) { return exp_neg_lanes<float, 1>(x); };  // (template commas vs macros)
  EXPECT_EQ(exp1(0.0f), 1.0f);
  EXPECT_LT(exp1(-1000.0f), 1e-37f);
}

TEST(RasterMath, FloorAndCeilToInt) {
  for (float x : {-3.5f, -3.0f, -0.25f, 0.0f, 0.25f, 2.0f, 7.75f, 1e6f}) {
    EXPECT_EQ(floor_to_int(x), int(std::floor(x))) << x;
    EXPECT_EQ(ceil_to_int(x), int(std::ceil(x))) << x;
  }
}

// The kernels visit only the row spans of footprint_row_spans; every pixel of the square where
// alpha >= alpha_min must lie inside them, or the native image would differ from the rule. The
// vector (8 rows at a time) and scalar forms must agree exactly.
TEST(RasterMath, RowSpansCoverEveryPixelAboveAlphaMin) {
  std::mt19937 rng(1);
  std::uniform_real_distribution<double> uni(0, 1);
  const int width = 64, height = 48;
  const double alpha_min = 1.0 / 255;
  int covered = 0;
  for (int trial = 0; trial < 300; ++trial) {
    // A random 2D covariance (eigenvalues 0.3 to 400 px^2) and its conic.
    const double l1 = 0.3 + 400 * std::pow(uni(rng), 3), l2 = 0.3 + 400 * std::pow(uni(rng), 3);
    const double th = 3.14159 * uni(rng), c = std::cos(th), s = std::sin(th);
    const double p = c * c * l1 + s * s * l2, q = c * s * (l1 - l2), r = s * s * l1 + c * c * l2;
    const double det = p * r - q * q;
    const float mean2d[2] = {float(width * uni(rng)), float(height * uni(rng))};
    const float conic[3] = {float(r / det), float(-q / det), float(p / det)};
    const float opacity = float(0.01 + 0.99 * uni(rng));
    const int32_t radius = int32_t(std::ceil(3 * std::sqrt(std::max(l1, l2))));
    Footprint<float> fp;
    if (!make_footprint(mean2d, conic, opacity, radius, alpha_min, width, height, fp)) continue;
    std::vector<int32_t> lo(height + 8), hi(height + 8), lo1(height), hi1(height);
    footprint_row_spans<float, 8>(fp, 0, height, 0, width - 1, lo.data(), hi.data());
    footprint_row_spans<float, 1>(fp, 0, height, 0, width - 1, lo1.data(), hi1.data());
    for (int v = 0; v < height; ++v) ASSERT_TRUE(lo[v] == lo1[v] && hi[v] == hi1[v]) << "row " << v;
    for (int v = 0; v < height; ++v) {
      for (int u = 0; u < width; ++u) {
        const float dx = float(u) - mean2d[0], dy = float(v) - mean2d[1];
        const float sigma = 0.5f * (conic[0] * dx * dx + conic[2] * dy * dy) + conic[1] * dx * dy;
        const bool in_square = std::abs(dx) <= float(radius) && std::abs(dy) <= float(radius);
        if (!in_square || !(opacity * std::exp(-sigma) >= float(alpha_min))) continue;
        ++covered;
        EXPECT_TRUE(v >= fp.r0 && v <= fp.r1 && u >= lo[v] && u <= hi[v])
            << "trial " << trial << " pixel " << u << "," << v;
      }
    }
  }
  EXPECT_GT(covered, 10000);
}

TEST(RasterMath, QuaternionVjpMatchesFiniteDifferences) {
  const double q[4] = {0.4, -1.2, 0.7, 0.3};
  const double G[9] = {0.3, -1.0, 0.2, 0.5, 0.1, -0.7, 0.9, 0.4, -0.2};
  double R[9], qn[4], v[4];
  const double norm = coko::quat_to_rotmat_one(q, R, qn);
  coko::quat_to_rotmat_vjp(qn, norm, G, v);
  for (int k = 0; k < 4; ++k) {
    double qp[4] = {q[0], q[1], q[2], q[3]}, qm[4] = {q[0], q[1], q[2], q[3]};
    qp[k] += 1e-6;
    qm[k] -= 1e-6;
    double Rp[9], Rm[9], tmp[4], numeric = 0;
    coko::quat_to_rotmat_one(qp, Rp, tmp);
    coko::quat_to_rotmat_one(qm, Rm, tmp);
    for (int j = 0; j < 9; ++j) numeric += G[j] * (Rp[j] - Rm[j]) / 2e-6;
    EXPECT_NEAR(v[k], numeric, 1e-8);
  }
  const double zero[4] = {0, 0, 0, 0};
  const double n0 = coko::quat_to_rotmat_one(zero, R, qn);
  coko::quat_to_rotmat_vjp(qn, n0, G, v);
  for (double x : v) EXPECT_EQ(x, 0.0);
  for (int k = 0; k < 9; ++k) EXPECT_EQ(R[k], (k % 4 == 0) ? 1.0 : 0.0);
}
