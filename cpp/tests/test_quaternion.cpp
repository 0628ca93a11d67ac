#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "cokoslam/core/quaternion.hpp"

TEST(QuatToRotmat, IdentityAndZero) {
  std::vector<double> q = {1, 0, 0, 0, 0, 0, 0, 0};
  std::vector<double> R(18);
  coko::quat_to_rotmat(q.data(), 2, R.data(), 1);
  for (int m = 0; m < 2; ++m)
    for (int k = 0; k < 9; ++k) EXPECT_DOUBLE_EQ(R[9 * m + k], (k % 4 == 0) ? 1.0 : 0.0);
}

TEST(QuatToRotmat, NinetyDegreesAboutZUnnormalised) {
  // 2 * (cos 45, 0, 0, sin 45): normalisation must happen inside.
  const double c = 2 * std::cos(M_PI / 4), s = 2 * std::sin(M_PI / 4);
  std::vector<float> q = {float(c), 0.f, 0.f, float(s)};
  std::vector<float> R(9);
  coko::quat_to_rotmat(q.data(), 1, R.data(), 1);
  const float expected[9] = {0, -1, 0, 1, 0, 0, 0, 0, 1};
  for (int k = 0; k < 9; ++k) EXPECT_NEAR(R[k], expected[k], 1e-6);
}
