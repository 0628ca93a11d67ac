// Projection math (cokoslam/raster/project_math.hpp): known Gaussians, culling, the VJP against
// central finite differences, and the float lanes (project_lanes.hpp) against the scalar code.
// As in project.cpp: no fused multiply-adds, so the scalar and lane code here round alike.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("fp-contract=off")
#pragma GCC diagnostic ignored "-Wpsabi"
#endif
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "cokoslam/core/quaternion.hpp"
#include "cokoslam/raster/project_lanes.hpp"
#include "cokoslam/raster/project_math.hpp"

using coko::raster::CameraConsts;
using coko::raster::PinholeCamera;
using coko::raster::ProjectState;
using coko::raster::project_one;
using coko::raster::project_one_vjp;

namespace {

PinholeCamera make_camera(bool posed) {
  PinholeCamera cam{};
  for (int k = 0; k < 16; ++k) cam.viewmat[k] = (k % 5 == 0) ? 1.0 : 0.0;
  if (posed) {  // rotation of 0.3 rad about z, then a translation
    const double c = std::cos(0.3), s = std::sin(0.3);
    cam.viewmat[0] = c; cam.viewmat[1] = -s; cam.viewmat[4] = s; cam.viewmat[5] = c;
    cam.viewmat[3] = 0.1; cam.viewmat[7] = -0.2; cam.viewmat[11] = 0.3;
  }
  cam.fx = 50; cam.fy = 60; cam.cx = 19; cam.cy = 14.5;
  cam.width = 40; cam.height = 30;
  cam.near_plane = 0.1; cam.far_plane = 10;
  return cam;
}

}  // namespace

TEST(RasterProject, IsotropicGaussianOnTheOpticalAxis) {
  const CameraConsts<double> cc(make_camera(false), 0.3);
  const double mean[3] = {0, 0, 2}, quat[4] = {2, 0, 0, 0}, scale[3] = {0.05, 0.05, 0.05};
  ProjectState<double> st;
  ASSERT_TRUE(project_one(cc, mean, quat, scale, st));
  EXPECT_DOUBLE_EQ(st.mean2d[0], 19.0);
  EXPECT_DOUBLE_EQ(st.mean2d[1], 14.5);
  EXPECT_DOUBLE_EQ(st.t[2], 2.0);
  const double var_u = std::pow(50 * 0.05 / 2, 2) + 0.3, var_v = std::pow(60 * 0.05 / 2, 2) + 0.3;
  EXPECT_NEAR(st.conic[0], 1 / var_u, 1e-12);
  EXPECT_NEAR(st.conic[1], 0.0, 1e-12);
  EXPECT_NEAR(st.conic[2], 1 / var_v, 1e-12);
  EXPECT_EQ(st.radius, int(std::ceil(3 * std::sqrt(var_v))));
}

TEST(RasterProject, CovarianceMatchesDirectFormula) {
  const PinholeCamera cam = make_camera(true);
  const CameraConsts<double> cc(cam, 0.3);
  const double mean[3] = {0.3, -0.2, 3}, quat[4] = {0.8, 0.3, -0.5, 0.2}, scale[3] = {0.2, 0.05, 0.01};
  ProjectState<double> st;
  ASSERT_TRUE(project_one(cc, mean, quat, scale, st));
  // Sigma2 = J W R S^2 R^T W^T J^T + 0.3 I with plain loops.
  double R[9], qn[4];
  coko::quat_to_rotmat_one(quat, R, qn);
  double cov[9] = {};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      for (int k = 0; k < 3; ++k) cov[3 * i + j] += R[3 * i + k] * scale[k] * scale[k] * R[3 * j + k];
  double W[9], V[9] = {}, t[3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) W[3 * i + j] = cam.viewmat[4 * i + j];
    t[i] = cam.viewmat[4 * i + 3] + W[3 * i] * mean[0] + W[3 * i + 1] * mean[1] + W[3 * i + 2] * mean[2];
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) V[3 * i + j] += W[3 * i + a] * cov[3 * a + b] * W[3 * j + b];
  const double J[6] = {50 / t[2], 0, -50 * t[0] / (t[2] * t[2]), 0, 60 / t[2], -60 * t[1] / (t[2] * t[2])};
  double S2[4] = {};
  for (int r = 0; r < 2; ++r)
    for (int c = 0; c < 2; ++c)
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) S2[2 * r + c] += J[3 * r + a] * V[3 * a + b] * J[3 * c + b];
  EXPECT_NEAR(st.p, S2[0] + 0.3, 1e-12);
  EXPECT_NEAR(st.q, S2[1], 1e-12);
  EXPECT_NEAR(st.s, S2[3] + 0.3, 1e-12);
  EXPECT_NEAR(st.mean2d[0], 50 * t[0] / t[2] + 19, 1e-12);
  EXPECT_NEAR(st.mean2d[1], 60 * t[1] / t[2] + 14.5, 1e-12);
}

TEST(RasterProject, Culling) {
  const CameraConsts<double> cc(make_camera(false), 0.3);
  const double quat[4] = {1, 0, 0, 0}, scale[3] = {0.01, 0.01, 0.01};
  ProjectState<double> st;
  const double near_fail[3] = {0, 0, 0.05}, far_fail[3] = {0, 0, 11}, behind[3] = {0, 0, -1}, aside[3] = {5, 0, 1};
  const double at_near[3] = {0, 0, 0.1}, at_far[3] = {0, 0, 10};
  EXPECT_FALSE(project_one(cc, near_fail, quat, scale, st));
  EXPECT_FALSE(project_one(cc, far_fail, quat, scale, st));
  EXPECT_FALSE(project_one(cc, behind, quat, scale, st));
  EXPECT_FALSE(project_one(cc, aside, quat, scale, st));
  EXPECT_EQ(st.radius, 0);
  EXPECT_TRUE(project_one(cc, at_near, quat, scale, st));
  EXPECT_TRUE(project_one(cc, at_far, quat, scale, st));
}

TEST(RasterProject, VjpMatchesFiniteDifferences) {
  const CameraConsts<double> cc(make_camera(true), 0.3);
  std::mt19937 rng(3);
  std::normal_distribution<double> normal;
  double x[10] = {0.3, -0.2, 3, 0.8, 0.3, -0.5, 0.2, 0.2, 0.05, 0.08};  // mean, quat, scale
  double g[6];  // cotangents of mean2d (2), conic (3), depth (1)
  for (double& v : g) v = normal(rng);
  auto loss = [&](const double* p) {
    ProjectState<double> st;
    EXPECT_TRUE(project_one(cc, p, p + 3, p + 7, st));
    return g[0] * st.mean2d[0] + g[1] * st.mean2d[1] + g[2] * st.conic[0] + g[3] * st.conic[1] + g[4] * st.conic[2] +
           g[5] * st.t[2];
  };
  ProjectState<double> st;
  ASSERT_TRUE(project_one(cc, x, x + 3, x + 7, st));
  double v[10];
  project_one_vjp(cc, x + 7, st, g, g + 2, g[5], v, v + 3, v + 7);
  for (int k = 0; k < 10; ++k) {
    double xp[10], xm[10];
    for (int j = 0; j < 10; ++j) xp[j] = xm[j] = x[j];
    const double eps = 1e-6;
    xp[k] += eps;
    xm[k] -= eps;
    const double numeric = (loss(xp) - loss(xm)) / (2 * eps);
    EXPECT_NEAR(v[k], numeric, 1e-6 * (1 + std::abs(numeric))) << "input " << k;
  }
}

TEST(RasterProject, ClampedJacobianIsUsedOffScreen) {
  // x/z far beyond the image: the footprint uses the clamped x/z, so it stays bounded.
  const PinholeCamera cam = make_camera(false);
  const CameraConsts<double> cc(cam, 0.3);
  const double quat[4] = {1, 0, 0, 0}, scale[3] = {1.0, 1.0, 1.0};
  const double mean[3] = {2.5, 0, 1};  // x/z = 2.5 > lim_x_pos
  ProjectState<double> st;
  project_one(cc, mean, quat, scale, st);
  EXPECT_TRUE(st.clamp_x);
  EXPECT_DOUBLE_EQ(st.ux, cc.lim_x_pos);
  EXPECT_NEAR(cc.lim_x_pos, (40 - 0.5 - 19) / 50.0 + 0.3 * 20 / 50.0, 1e-7);
}

// project_lanes gives every lane the bits project_one gives that Gaussian: visible ones in front,
// behind and beside the camera, clamped Jacobians, zero and unnormalised quaternions, tiny and
// huge scales, and a remainder shorter than a lane group.
template <int L>
void expect_lanes_match_scalar(const char* what) {
  SCOPED_TRACE(what);
  const CameraConsts<float> cc(make_camera(true), 0.3);
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  const int n = 64 * L;
  std::vector<float> means(3 * n), quats(4 * n), scales(3 * n);
  for (int i = 0; i < n; ++i) {
    means[3 * i] = 3.f * u(rng), means[3 * i + 1] = 3.f * u(rng), means[3 * i + 2] = 6.f * u(rng) + 4.f;
    for (int k = 0; k < 4; ++k) quats[4 * i + k] = (i % 17 == 3) ? 0.f : 2.f * u(rng);
    const float base = (i % 13 == 5) ? 40.f : (i % 11 == 2 ? 1e-4f : 0.2f);
    for (int k = 0; k < 3; ++k) scales[3 * i + k] = base * (1.1f + u(rng));
  }
  int visible = 0, culled = 0;
  for (int i0 = 0; i0 + L <= n; i0 += L) {
    coko::raster::ProjectLanes<L> lanes;
    coko::raster::project_lanes<L>(cc, &means[3 * i0], &quats[4 * i0], &scales[3 * i0], lanes);
    for (int l = 0; l < L; ++l) {
      const int i = i0 + l;
      ProjectState<float> st;
      const bool ok = project_one(cc, &means[3 * i], &quats[4 * i], &scales[3 * i], st);
      ASSERT_EQ(lanes.radius[l], ok ? st.radius : 0) << "Gaussian " << i;
      if (!ok) {
        ++culled;
        continue;
      }
      ++visible;
      ProjectState<float> got;
      lanes.extract(l, got);
      for (int k = 0; k < 2; ++k) ASSERT_EQ(got.mean2d[k], st.mean2d[k]) << "Gaussian " << i;
      for (int k = 0; k < 3; ++k) ASSERT_EQ(got.conic[k], st.conic[k]) << "Gaussian " << i;
      for (int k = 0; k < 3; ++k) ASSERT_EQ(got.t[k], st.t[k]) << "Gaussian " << i;
      for (int k = 0; k < 9; ++k) {
        ASSERT_EQ(got.R[k], st.R[k]) << "Gaussian " << i;
        ASSERT_EQ(got.M[k], st.M[k]) << "Gaussian " << i;
        ASSERT_EQ(got.V[k], st.V[k]) << "Gaussian " << i;
      }
      for (int k = 0; k < 4; ++k) ASSERT_EQ(got.qn[k], st.qn[k]) << "Gaussian " << i;
      ASSERT_EQ(got.qnorm, st.qnorm);
      ASSERT_EQ(got.clamp_x, st.clamp_x);
      ASSERT_EQ(got.clamp_y, st.clamp_y);
      ASSERT_EQ(got.ux, st.ux);
      ASSERT_EQ(got.uy, st.uy);
      ASSERT_EQ(got.det, st.det);
    }
  }
  EXPECT_GT(visible, n / 8);
  EXPECT_GT(culled, n / 8);
}

TEST(RasterProject, LanesGiveTheScalarBits) {
  expect_lanes_match_scalar<4>("4 lanes");
  expect_lanes_match_scalar<8>("8 lanes");
}

// project_lanes_vjp gives every visible lane the bits project_one_vjp gives that Gaussian.
template <int L>
void expect_lanes_vjp_match_scalar(const char* what) {
  SCOPED_TRACE(what);
  const CameraConsts<float> cc(make_camera(true), 0.3);
  std::mt19937 rng(11);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  const int n = 64 * L;
  std::vector<float> means(3 * n), quats(4 * n), scales(3 * n), v_m2(2 * n), v_c(3 * n), v_d(n);
  for (int i = 0; i < n; ++i) {
    means[3 * i] = 3.f * u(rng), means[3 * i + 1] = 3.f * u(rng), means[3 * i + 2] = 6.f * u(rng) + 4.f;
    for (int k = 0; k < 4; ++k) quats[4 * i + k] = (i % 17 == 3) ? 0.f : 2.f * u(rng);
    for (int k = 0; k < 3; ++k) scales[3 * i + k] = 0.2f * (1.1f + u(rng));
    for (int k = 0; k < 2; ++k) v_m2[2 * i + k] = u(rng);
    for (int k = 0; k < 3; ++k) v_c[3 * i + k] = u(rng);
    v_d[i] = u(rng);
  }
  int checked = 0, clamped = 0;
  for (int i0 = 0; i0 + L <= n; i0 += L) {
    coko::raster::ProjectLanes<L> lanes;
    coko::raster::project_lanes<L>(cc, &means[3 * i0], &quats[4 * i0], &scales[3 * i0], lanes);
    typename coko::raster::ProjectLanes<L>::V vm[3], vq[4], vs[3];
    coko::raster::project_lanes_vjp<L>(cc, &scales[3 * i0], lanes, &v_m2[2 * i0], &v_c[3 * i0], &v_d[i0], vm, vq, vs);
    for (int l = 0; l < L; ++l) {
      const int i = i0 + l;
      ProjectState<float> st;
      if (!project_one(cc, &means[3 * i], &quats[4 * i], &scales[3 * i], st)) continue;
      float em[3], eq[4], es[3];
      project_one_vjp(cc, &scales[3 * i], st, &v_m2[2 * i], &v_c[3 * i], v_d[i], em, eq, es);
      for (int k = 0; k < 3; ++k) ASSERT_EQ(vm[k][l], em[k]) << "Gaussian " << i;
      for (int k = 0; k < 4; ++k) ASSERT_EQ(vq[k][l], eq[k]) << "Gaussian " << i;
      for (int k = 0; k < 3; ++k) ASSERT_EQ(vs[k][l], es[k]) << "Gaussian " << i;
      ++checked;
      clamped += st.clamp_x || st.clamp_y;
    }
  }
  EXPECT_GT(checked, n / 8);
  EXPECT_GT(clamped, 0);
}

TEST(RasterProject, LanesVjpGivesTheScalarBits) {
  expect_lanes_vjp_match_scalar<4>("4 lanes");
  expect_lanes_vjp_match_scalar<8>("8 lanes");
}
