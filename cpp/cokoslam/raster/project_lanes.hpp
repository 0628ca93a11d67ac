// The float projection of L Gaussians at once (lanes.hpp), bit for bit what project_one
// (project_math.hpp) gives each of them: the same operations in the same order, with lane masks
// where project_one returns early. project.cpp and project_bwd.cpp use it for float inputs;
// float64 stays on project_one. Callers compile with fp-contract=off, so nothing is fused.
#pragma once
#include <cstdint>
#include <limits>

#include "cokoslam/raster/lanes.hpp"
#include "cokoslam/raster/project_math.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wpsabi"
#endif

namespace coko::raster {

// ProjectState, one lane per Gaussian.
template <int L>
struct ProjectLanes {
  using LN = Lanes<float, L>;
  using V = typename LN::V;
  using I = typename LN::I;
  V qn[4], qnorm, R[9], M[9], V3[9], t[3], ux, uy;
  I clamp_x, clamp_y;
  V j00, j02, j11, j12, p, q, s, det, conic[3], mean2d[2];
  I radius;  // 0 = culled

  // Lane l as project_one's state (the tests compare it field by field with project_one's).
  void extract(int l, ProjectState<float>& st) const {
    for (int k = 0; k < 4; ++k) st.qn[k] = qn[k][l];
    st.qnorm = qnorm[l];
    for (int k = 0; k < 9; ++k) st.R[k] = R[k][l], st.M[k] = M[k][l], st.V[k] = V3[k][l];
    for (int k = 0; k < 3; ++k) st.t[k] = t[k][l], st.conic[k] = conic[k][l];
    st.ux = ux[l], st.uy = uy[l];
    st.clamp_x = clamp_x[l] != 0, st.clamp_y = clamp_y[l] != 0;
    st.j00 = j00[l], st.j02 = j02[l], st.j11 = j11[l], st.j12 = j12[l];
    st.p = p[l], st.q = q[l], st.s = s[l], st.det = det[l];
    st.mean2d[0] = mean2d[0][l], st.mean2d[1] = mean2d[1][l];
    st.radius = radius[l];
  }
};

// Finite lanes: x - x is 0 for finite x, NaN for inf and NaN.
template <typename V>
COKO_INLINE auto finite_lanes(V x) {
  return (x - x) == 0.0f;
}

// Gaussians [0, L) of the arrays (means [L, 3], quats [L, 4], scales [L, 3]).
template <int L>
COKO_INLINE void project_lanes(const CameraConsts<float>& cam, const float* means, const float* quats,
                               const float* scales, ProjectLanes<L>& st) {
  using V = typename ProjectLanes<L>::V;
  using I = typename ProjectLanes<L>::I;
  V m[3], qr[4], sc[3];
  for (int l = 0; l < L; ++l) {
    for (int k = 0; k < 3; ++k) m[k][l] = means[3 * l + k], sc[k][l] = scales[3 * l + k];
    for (int k = 0; k < 4; ++k) qr[k][l] = quats[4 * l + k];
  }
  const float* W = cam.W;
  for (int r = 0; r < 3; ++r) st.t[r] = W[3 * r] * m[0] + W[3 * r + 1] * m[1] + W[3 * r + 2] * m[2] + cam.tvec[r];
  const V x = st.t[0], y = st.t[1], z = st.t[2];
  I ok = (z >= cam.near_plane) & (z <= cam.far_plane);

  // quat_to_rotmat_one: a zero or non-finite norm gives the identity.
  const V norm = sqrt_lanes<float, L>(qr[0] * qr[0] + qr[1] * qr[1] + qr[2] * qr[2] + qr[3] * qr[3]);
  const I degenerate = ~((norm > 0.0f) & finite_lanes(norm));
  const V zero{}, one = zero + 1.0f;
  const V w = select(degenerate, one, qr[0] / norm), qx = select(degenerate, zero, qr[1] / norm);
  const V qy = select(degenerate, zero, qr[2] / norm), qz = select(degenerate, zero, qr[3] / norm);
  st.qn[0] = w, st.qn[1] = qx, st.qn[2] = qy, st.qn[3] = qz;
  st.qnorm = select(degenerate, zero, norm);
  V* R = st.R;
  R[0] = 1 - 2 * (qy * qy + qz * qz); R[1] = 2 * (qx * qy - w * qz);       R[2] = 2 * (qx * qz + w * qy);
  R[3] = 2 * (qx * qy + w * qz);       R[4] = 1 - 2 * (qx * qx + qz * qz); R[5] = 2 * (qy * qz - w * qx);
  R[6] = 2 * (qx * qz - w * qy);       R[7] = 2 * (qy * qz + w * qx);       R[8] = 1 - 2 * (qx * qx + qy * qy);
  for (int k = 0; k < 9; ++k) R[k] = select(degenerate, (k % 4 == 0) ? one : zero, R[k]);

  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) st.M[3 * r + c] = R[3 * r + c] * sc[c];
  V Wv[9], Sigma[9], WS[9];
  for (int k = 0; k < 9; ++k) Wv[k] = zero + W[k];
  mat3_mul_bt(st.M, st.M, Sigma);
  mat3_mul(Wv, Sigma, WS);
  mat3_mul_bt(WS, Wv, st.V3);

  const V xz = x / z, yz = y / z;
  st.clamp_x = (xz < -cam.lim_x_neg) | (xz > cam.lim_x_pos);
  st.clamp_y = (yz < -cam.lim_y_neg) | (yz > cam.lim_y_pos);
  // std::min(std::max(v, lo), hi) as <algorithm> defines them: max(a, b) = a < b ? b : a,
  // min(a, b) = b < a ? b : a.
  const V ux_lo = select(xz < -cam.lim_x_neg, -(zero + cam.lim_x_neg), xz);
  const V uy_lo = select(yz < -cam.lim_y_neg, -(zero + cam.lim_y_neg), yz);
  st.ux = select(cam.lim_x_pos < ux_lo, zero + cam.lim_x_pos, ux_lo);
  st.uy = select(cam.lim_y_pos < uy_lo, zero + cam.lim_y_pos, uy_lo);
  st.j00 = cam.fx / z;
  st.j02 = -cam.fx * st.ux / z;
  st.j11 = cam.fy / z;
  st.j12 = -cam.fy * st.uy / z;

  const V* C = st.V3;
  const V a0 = st.j00 * C[0] + st.j02 * C[6], a1 = st.j00 * C[1] + st.j02 * C[7], a2 = st.j00 * C[2] + st.j02 * C[8];
  const V b1 = st.j11 * C[4] + st.j12 * C[7], b2 = st.j11 * C[5] + st.j12 * C[8];
  st.p = a0 * st.j00 + a2 * st.j02 + cam.eps2d;
  st.q = a1 * st.j11 + a2 * st.j12;
  st.s = b1 * st.j11 + b2 * st.j12 + cam.eps2d;
  st.det = st.p * st.s - st.q * st.q;
  ok = ok & (st.det > 0.0f) & finite_lanes(st.det);
  st.conic[0] = st.s / st.det;
  st.conic[1] = -st.q / st.det;
  st.conic[2] = st.p / st.det;

  // max_eigenvalue_2x2, then ceil(min(3 sqrt(lam), kMaxRadius)) as ceil_to_int rounds.
  const V mid = 0.5f * (st.p + st.s);
  const V disc = mid * mid - st.det;
  const V lam = mid + sqrt_lanes<float, L>(select(disc < 0.0f, zero, disc));
  V r3 = 3.0f * sqrt_lanes<float, L>(lam);
  r3 = select(float(kMaxRadius) < r3, zero + float(kMaxRadius), r3);
  r3 = select(ok, r3, zero);  // culled lanes may hold NaN; keep the int conversion defined
  const I ri = Lanes<float, L>::to_int(r3);
  const V r = Lanes<float, L>::to_float(select(Lanes<float, L>::to_float(ri) < r3, ri + 1, ri));
  st.mean2d[0] = cam.fx * x / z + cam.cx;
  st.mean2d[1] = cam.fy * y / z + cam.cy;
  const I on_screen = (st.mean2d[0] + r >= 0.0f) & (st.mean2d[0] - r <= cam.u_max) & (st.mean2d[1] + r >= 0.0f) &
                      (st.mean2d[1] - r <= cam.v_max);
  ok = ok & on_screen & (r > 0.0f);
  st.radius = select(ok, Lanes<float, L>::to_int(r), I{});
}


// project_one_vjp for L Gaussians whose state project_lanes computed: the same operations in the
// same order (so the same bits), with masks for its branches. Lanes whose Gaussian is culled get
// values that callers must not use.
template <int L>
COKO_INLINE void project_lanes_vjp(const CameraConsts<float>& cam, const float* scales, const ProjectLanes<L>& st,
                                   const float* v_mean2d, const float* v_conic, const float* v_depth,
                                   typename ProjectLanes<L>::V v_mean[3], typename ProjectLanes<L>::V v_quat[4],
                                   typename ProjectLanes<L>::V v_scale[3]) {
  using V = typename ProjectLanes<L>::V;
  V sc[3], vm2[2], vc[3], vd;
  for (int l = 0; l < L; ++l) {
    for (int k = 0; k < 3; ++k) sc[k][l] = scales[3 * l + k], vc[k][l] = v_conic[3 * l + k];
    for (int k = 0; k < 2; ++k) vm2[k][l] = v_mean2d[2 * l + k];
    vd[l] = v_depth[l];
  }
  const V zero{};
  const V x = st.t[0], y = st.t[1], z = st.t[2];
  const V a = st.conic[0], b = st.conic[1], c = st.conic[2];
  const V ga = vc[0], gb = 0.5f * vc[1], gc = vc[2];
  const V k00 = a * ga + b * gb, k01 = a * gb + b * gc, k10 = b * ga + c * gb, k11 = b * gb + c * gc;
  const V g_p = -(k00 * a + k01 * b);
  const V g_q = -(k00 * b + k01 * c);
  const V g_s = -(k10 * b + k11 * c);

  const V J[6] = {st.j00, zero, st.j02, zero, st.j11, st.j12};
  const V G2[4] = {g_p, g_q, g_q, g_s};
  V GJ[6];
  for (int r = 0; r < 2; ++r)
    for (int k = 0; k < 3; ++k) GJ[3 * r + k] = G2[2 * r] * J[k] + G2[2 * r + 1] * J[3 + k];
  V v_V[9];
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 3; ++k) v_V[3 * i + k] = J[i] * GJ[k] + J[3 + i] * GJ[3 + k];
  V v_J[6];
  for (int r = 0; r < 2; ++r)
    for (int k = 0; k < 3; ++k)
      v_J[3 * r + k] = 2 * (GJ[3 * r] * st.V3[k] + GJ[3 * r + 1] * st.V3[3 + k] + GJ[3 * r + 2] * st.V3[6 + k]);

  V v_t[3] = {zero, zero, vd};
  const V iz = 1.0f / z, iz2 = iz * iz;
  v_t[0] += vm2[0] * cam.fx * iz;
  v_t[1] += vm2[1] * cam.fy * iz;
  v_t[2] -= (vm2[0] * cam.fx * x + vm2[1] * cam.fy * y) * iz2;
  v_t[2] -= v_J[0] * cam.fx * iz2 + v_J[4] * cam.fy * iz2;
  v_t[2] += v_J[2] * cam.fx * st.ux * iz2;
  v_t[0] = select(st.clamp_x, v_t[0], v_t[0] - v_J[2] * cam.fx * iz2);
  v_t[2] = select(st.clamp_x, v_t[2], v_t[2] + v_J[2] * cam.fx * x * iz2 * iz);
  v_t[2] += v_J[5] * cam.fy * st.uy * iz2;
  v_t[1] = select(st.clamp_y, v_t[1], v_t[1] - v_J[5] * cam.fy * iz2);
  v_t[2] = select(st.clamp_y, v_t[2], v_t[2] + v_J[5] * cam.fy * y * iz2 * iz);
  const float* W = cam.W;
  for (int k = 0; k < 3; ++k) v_mean[k] = W[k] * v_t[0] + W[3 + k] * v_t[1] + W[6 + k] * v_t[2];

  V Wv[9], tmp[9], v_Sigma[9], v_M[9];
  for (int k = 0; k < 9; ++k) Wv[k] = zero + W[k];
  mat3_mul_at(Wv, v_V, tmp);
  mat3_mul(tmp, Wv, v_Sigma);
  mat3_mul(v_Sigma, st.M, v_M);
  for (int k = 0; k < 9; ++k) v_M[k] *= 2;
  V G[9];
  for (int r = 0; r < 3; ++r)
    for (int cc = 0; cc < 3; ++cc) G[3 * r + cc] = v_M[3 * r + cc] * sc[cc];
  for (int cc = 0; cc < 3; ++cc)
    v_scale[cc] = v_M[cc] * st.R[cc] + v_M[3 + cc] * st.R[3 + cc] + v_M[6 + cc] * st.R[6 + cc];

  // quat_to_rotmat_vjp (core/quaternion.hpp); a zero quaternion (qnorm 0) gets a zero gradient.
  const V w = st.qn[0], qx = st.qn[1], qy = st.qn[2], qz = st.qn[3];
  const V gw = 2 * (-qz * G[1] + qy * G[2] + qz * G[3] - qx * G[5] - qy * G[6] + qx * G[7]);
  const V gx = 2 * (qy * G[1] + qz * G[2] + qy * G[3] - 2 * qx * G[4] - w * G[5] + qz * G[6] + w * G[7] -
                    2 * qx * G[8]);
  const V gy = 2 * (-2 * qy * G[0] + qx * G[1] + w * G[2] + qx * G[3] + qz * G[5] - w * G[6] + qz * G[7] -
                    2 * qy * G[8]);
  const V gz = 2 * (-2 * qz * G[0] - w * G[1] + qx * G[2] + w * G[3] - 2 * qz * G[4] + qy * G[5] + qx * G[6] +
                    qy * G[7]);
  const V dot = w * gw + qx * gx + qy * gy + qz * gz;
  const auto zero_norm = ~(st.qnorm > 0.0f);
  v_quat[0] = select(zero_norm, zero, (gw - w * dot) / st.qnorm);
  v_quat[1] = select(zero_norm, zero, (gx - qx * dot) / st.qnorm);
  v_quat[2] = select(zero_norm, zero, (gy - qy * dot) / st.qnorm);
  v_quat[3] = select(zero_norm, zero, (gz - qz * dot) / st.qnorm);
}

}  // namespace coko::raster

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif
