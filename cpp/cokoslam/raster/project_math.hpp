// Per-Gaussian EWA projection and its vector-Jacobian product (pure math, no threads).
// The Python twin is rasterizer/_reference.py::_project; both follow docs/conventions.md:
//   t = W mean + tvec                              (camera frame, W = viewmat[:3, :3])
//   culled if z < near or z > far
//   Sigma = R(q) S S^T R(q)^T, V = W Sigma W^T    (3D covariance in the camera frame)
//   J = [[fx/z, 0, -fx ux/z], [0, fy/z, -fy uy/z]], ux = clamp(x/z, -lim_x_neg, lim_x_pos)
//   Sigma2 = J V J^T + eps2d I, culled if det <= 0 (or not finite)
//   conic = Sigma2^-1 stored as (a, b, c) = ([0,0], [0,1], [1,1])
//   radius = ceil(3 sqrt(lambda_max)), culled if the square [mean2d +- radius] holds no pixel centre
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>

#include "cokoslam/core/quaternion.hpp"
#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/tile_math.hpp"

namespace coko::raster {

// Camera constants in the working precision, built once per call.
template <typename S>
struct CameraConsts {
  S W[9], tvec[3];
  S fx, fy, cx, cy;
  S near_plane, far_plane;
  S lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos;
  S u_max, v_max;  // largest pixel-centre coordinates: width - 1, height - 1
  S eps2d;

  CameraConsts(const PinholeCamera& cam, double eps) {
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) W[3 * r + c] = S(cam.viewmat[4 * r + c]);
      tvec[r] = S(cam.viewmat[4 * r + 3]);
    }
    fx = S(cam.fx); fy = S(cam.fy); cx = S(cam.cx); cy = S(cam.cy);
    near_plane = S(cam.near_plane); far_plane = S(cam.far_plane);
    lim_x_neg = S(cam.lim_x_neg()); lim_x_pos = S(cam.lim_x_pos());
    lim_y_neg = S(cam.lim_y_neg()); lim_y_pos = S(cam.lim_y_pos());
    u_max = S(cam.width - 1); v_max = S(cam.height - 1);
    eps2d = S(eps);
  }
};

// Everything the forward computes for one Gaussian; the VJP reuses it.
template <typename S>
struct ProjectState {
  S qn[4], qnorm;    // unit quaternion and |q| (0 for a zero quaternion)
  S R[9], M[9];      // rotation, M = R diag(scale)
  S V[9];            // camera-frame 3D covariance
  S t[3];            // camera-frame centre
  S ux, uy;          // clamped x/z, y/z used in J
  bool clamp_x, clamp_y;
  S j00, j02, j11, j12;  // nonzero entries of J
  S p, q, s;         // Sigma2 = [[p, q], [q, s]] including eps2d
  S det;
  S conic[3];        // a, b, c
  S mean2d[2];
  int32_t radius;    // 0 = culled
};

// 3x3 row-major helpers.
template <typename S>
inline void mat3_mul(const S* A, const S* B, S* C) {  // C = A B
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) C[3 * r + c] = A[3 * r] * B[c] + A[3 * r + 1] * B[3 + c] + A[3 * r + 2] * B[6 + c];
}
template <typename S>
inline void mat3_mul_bt(const S* A, const S* B, S* C) {  // C = A B^T
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c)
      C[3 * r + c] = A[3 * r] * B[3 * c] + A[3 * r + 1] * B[3 * c + 1] + A[3 * r + 2] * B[3 * c + 2];
}
template <typename S>
inline void mat3_mul_at(const S* A, const S* B, S* C) {  // C = A^T B
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) C[3 * r + c] = A[r] * B[c] + A[3 + r] * B[3 + c] + A[6 + r] * B[6 + c];
}

// Largest eigenvalue of the symmetric 2x2 [[p, q], [q, s]] with determinant det.
template <typename S>
inline S max_eigenvalue_2x2(S p, S s, S det) {
  const S mid = S(0.5) * (p + s);
  return mid + std::sqrt(std::max(mid * mid - det, S(0)));
}

// Forward projection of one Gaussian. Returns false (and radius 0) when it is culled.
template <typename S>
inline bool project_one(const CameraConsts<S>& cam, const S* mean, const S* quat, const S* scale,
                        ProjectState<S>& st) {
  st.radius = 0;
  const S* W = cam.W;
  // Written out left to right so that the Python twin computes bitwise-identical depths
  // (the depth sort order must agree exactly between backends).
  st.t[0] = W[0] * mean[0] + W[1] * mean[1] + W[2] * mean[2] + cam.tvec[0];
  st.t[1] = W[3] * mean[0] + W[4] * mean[1] + W[5] * mean[2] + cam.tvec[1];
  st.t[2] = W[6] * mean[0] + W[7] * mean[1] + W[8] * mean[2] + cam.tvec[2];
  const S x = st.t[0], y = st.t[1], z = st.t[2];
  if (!(z >= cam.near_plane && z <= cam.far_plane)) return false;

  st.qnorm = quat_to_rotmat_one(quat, st.R, st.qn);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) st.M[3 * r + c] = st.R[3 * r + c] * scale[c];
  S Sigma[9], WS[9];
  mat3_mul_bt(st.M, st.M, Sigma);  // R S S^T R^T
  mat3_mul(W, Sigma, WS);
  mat3_mul_bt(WS, W, st.V);  // W Sigma W^T

  const S xz = x / z, yz = y / z;
  st.clamp_x = xz < -cam.lim_x_neg || xz > cam.lim_x_pos;
  st.clamp_y = yz < -cam.lim_y_neg || yz > cam.lim_y_pos;
  st.ux = std::min(std::max(xz, -cam.lim_x_neg), cam.lim_x_pos);
  st.uy = std::min(std::max(yz, -cam.lim_y_neg), cam.lim_y_pos);
  st.j00 = cam.fx / z;
  st.j02 = -cam.fx * st.ux / z;
  st.j11 = cam.fy / z;
  st.j12 = -cam.fy * st.uy / z;

  // Sigma2 = J V J^T with J's zero entries skipped.
  const S* V = st.V;
  const S a0 = st.j00 * V[0] + st.j02 * V[6], a1 = st.j00 * V[1] + st.j02 * V[7], a2 = st.j00 * V[2] + st.j02 * V[8];
  const S b1 = st.j11 * V[4] + st.j12 * V[7], b2 = st.j11 * V[5] + st.j12 * V[8];
  st.p = a0 * st.j00 + a2 * st.j02 + cam.eps2d;
  st.q = a1 * st.j11 + a2 * st.j12;
  st.s = b1 * st.j11 + b2 * st.j12 + cam.eps2d;
  st.det = st.p * st.s - st.q * st.q;
  if (!(st.det > S(0)) || !std::isfinite(st.det)) return false;
  st.conic[0] = st.s / st.det;
  st.conic[1] = -st.q / st.det;
  st.conic[2] = st.p / st.det;

  const S lam = max_eigenvalue_2x2(st.p, st.s, st.det);
  // ceil(min(x, 2^30)) == min(ceil(x), 2^30): clamp first so the int conversion is defined.
  const S r = S(ceil_to_int(std::min(S(3) * std::sqrt(lam), S(kMaxRadius))));
  st.mean2d[0] = cam.fx * x / z + cam.cx;
  st.mean2d[1] = cam.fy * y / z + cam.cy;
  const bool on_screen = st.mean2d[0] + r >= S(0) && st.mean2d[0] - r <= cam.u_max && st.mean2d[1] + r >= S(0) &&
                         st.mean2d[1] - r <= cam.v_max;
  if (!on_screen || !(r > S(0))) return false;
  st.radius = static_cast<int32_t>(r);
  return true;
}

// VJP of project_one for a visible Gaussian: (v_mean2d, v_conic, v_depth) -> (v_mean, v_quat, v_scale).
template <typename S>
inline void project_one_vjp(const CameraConsts<S>& cam, const S* scale, const ProjectState<S>& st,
                            const S* v_mean2d,  // [2]
                            const S* v_conic,   // [3]
                            S v_depth,
                            S* v_mean,          // [3] out
                            S* v_quat,          // [4] out
                            S* v_scale) {       // [3] out
  const S x = st.t[0], y = st.t[1], z = st.t[2];
  const S a = st.conic[0], b = st.conic[1], c = st.conic[2];
  // conic K = Sigma2^-1: v_Sigma2 = -K G_K K with G_K the symmetric matrix of v_conic
  // (b stands for both off-diagonal entries, hence the halves).
  const S ga = v_conic[0], gb = S(0.5) * v_conic[1], gc = v_conic[2];
  const S k00 = a * ga + b * gb, k01 = a * gb + b * gc, k10 = b * ga + c * gb, k11 = b * gb + c * gc;  // K G_K
  const S g_p = -(k00 * a + k01 * b);
  const S g_q = -(k00 * b + k01 * c);  // symmetric: equals -(k10 * a + k11 * b)
  const S g_s = -(k10 * b + k11 * c);
  (void)k10;

  // Sigma2 = J V J^T (+ eps I): v_V = J^T G J, v_J = 2 G J V with G = [[g_p, g_q], [g_q, g_s]].
  const S J[6] = {st.j00, S(0), st.j02, S(0), st.j11, st.j12};
  const S G2[4] = {g_p, g_q, g_q, g_s};
  S GJ[6];  // G J, [2, 3]
  for (int r = 0; r < 2; ++r)
    for (int k = 0; k < 3; ++k) GJ[3 * r + k] = G2[2 * r] * J[k] + G2[2 * r + 1] * J[3 + k];
  S v_V[9];
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 3; ++k) v_V[3 * i + k] = J[i] * GJ[k] + J[3 + i] * GJ[3 + k];
  S v_J[6];
  for (int r = 0; r < 2; ++r)
    for (int k = 0; k < 3; ++k)
      v_J[3 * r + k] = 2 * (GJ[3 * r] * st.V[k] + GJ[3 * r + 1] * st.V[3 + k] + GJ[3 * r + 2] * st.V[6 + k]);

  // Camera-frame centre: through mean2d, J and the depth.
  S v_t[3] = {S(0), S(0), v_depth};
  const S iz = S(1) / z, iz2 = iz * iz;
  v_t[0] += v_mean2d[0] * cam.fx * iz;
  v_t[1] += v_mean2d[1] * cam.fy * iz;
  v_t[2] -= (v_mean2d[0] * cam.fx * x + v_mean2d[1] * cam.fy * y) * iz2;
  v_t[2] -= v_J[0] * cam.fx * iz2 + v_J[4] * cam.fy * iz2;  // j00 = fx/z, j11 = fy/z
  // j02 = -fx ux / z: explicit z term, plus ux = x/z when not clamped.
  v_t[2] += v_J[2] * cam.fx * st.ux * iz2;
  if (!st.clamp_x) {
    v_t[0] -= v_J[2] * cam.fx * iz2;
    v_t[2] += v_J[2] * cam.fx * x * iz2 * iz;
  }
  v_t[2] += v_J[5] * cam.fy * st.uy * iz2;
  if (!st.clamp_y) {
    v_t[1] -= v_J[5] * cam.fy * iz2;
    v_t[2] += v_J[5] * cam.fy * y * iz2 * iz;
  }
  const S* W = cam.W;
  for (int k = 0; k < 3; ++k) v_mean[k] = W[k] * v_t[0] + W[3 + k] * v_t[1] + W[6 + k] * v_t[2];

  // V = W Sigma W^T: v_Sigma = W^T v_V W; Sigma = M M^T: v_M = 2 v_Sigma M.
  S tmp[9], v_Sigma[9], v_M[9];
  mat3_mul_at(W, v_V, tmp);
  mat3_mul(tmp, W, v_Sigma);
  mat3_mul(v_Sigma, st.M, v_M);
  for (int k = 0; k < 9; ++k) v_M[k] *= 2;
  // M = R diag(scale).
  S v_R[9];
  for (int r = 0; r < 3; ++r)
    for (int cc = 0; cc < 3; ++cc) v_R[3 * r + cc] = v_M[3 * r + cc] * scale[cc];
  for (int cc = 0; cc < 3; ++cc)
    v_scale[cc] = v_M[cc] * st.R[cc] + v_M[3 + cc] * st.R[3 + cc] + v_M[6 + cc] * st.R[6 + cc];
  quat_to_rotmat_vjp(st.qn, st.qnorm, v_R, v_quat);
}

}  // namespace coko::raster
