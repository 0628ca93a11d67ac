// Quaternion helpers shared by the native kernels. Quaternions are wxyz in memory (docs/conventions.md).
#pragma once
#include <cmath>
#include <cstdint>

namespace coko {

// Rotation matrices (row-major 3x3) of N quaternions; each quaternion is normalised first.
// A zero quaternion maps to the identity rotation (a degenerate input must not produce NaNs).
template <typename scalar_t>
void quat_to_rotmat(const scalar_t* quats,  // [N, 4] wxyz
                    int64_t n,
                    scalar_t* rotmats,      // [N, 3, 3] row-major
                    int num_threads);

// One quaternion -> row-major rotation matrix of the normalised quaternion. Returns the norm
// |q| and writes the unit quaternion to `qn`; a zero (or non-finite-norm) quaternion gives the
// identity, qn = (1, 0, 0, 0) and returns 0.
template <typename scalar_t>
inline scalar_t quat_to_rotmat_one(const scalar_t* q,  // [4] wxyz, any norm
                                   scalar_t* R,        // [3, 3] row-major
                                   scalar_t* qn) {     // [4] unit quaternion used
  const scalar_t norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  if (!(norm > scalar_t(0)) || !std::isfinite(norm)) {
    for (int k = 0; k < 9; ++k) R[k] = (k % 4 == 0) ? scalar_t(1) : scalar_t(0);
    qn[0] = 1; qn[1] = qn[2] = qn[3] = 0;
    return scalar_t(0);
  }
  const scalar_t w = q[0] / norm, x = q[1] / norm, y = q[2] / norm, z = q[3] / norm;
  qn[0] = w; qn[1] = x; qn[2] = y; qn[3] = z;
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
  return norm;
}

// Vector-Jacobian product of quat_to_rotmat_one: v_R (gradient of the loss w.r.t. R) -> v_q
// (w.r.t. the raw, unnormalised quaternion), including the normalisation q / |q|.
// A zero quaternion (norm == 0) gets a zero gradient.
template <typename scalar_t>
inline void quat_to_rotmat_vjp(const scalar_t* qn,   // [4] unit quaternion from quat_to_rotmat_one
                               scalar_t norm,        // |q| from quat_to_rotmat_one
                               const scalar_t* G,    // [3, 3] v_R row-major
                               scalar_t* v_q) {      // [4] out
  if (!(norm > scalar_t(0))) {
    v_q[0] = v_q[1] = v_q[2] = v_q[3] = 0;
    return;
  }
  const scalar_t w = qn[0], x = qn[1], y = qn[2], z = qn[3];
  // d R / d(w, x, y, z) of the entries above, contracted with G.
  const scalar_t gw = 2 * (-z * G[1] + y * G[2] + z * G[3] - x * G[5] - y * G[6] + x * G[7]);
  const scalar_t gx = 2 * (y * G[1] + z * G[2] + y * G[3] - 2 * x * G[4] - w * G[5] + z * G[6] + w * G[7] -
                           2 * x * G[8]);
  const scalar_t gy = 2 * (-2 * y * G[0] + x * G[1] + w * G[2] + x * G[3] + z * G[5] - w * G[6] + z * G[7] -
                           2 * y * G[8]);
  const scalar_t gz = 2 * (-2 * z * G[0] - w * G[1] + x * G[2] + w * G[3] - 2 * z * G[4] + y * G[5] + x * G[6] +
                           y * G[7]);
  // Through the normalisation: v_q = (v_qn - qn (qn . v_qn)) / |q|.
  const scalar_t dot = w * gw + x * gx + y * gy + z * gz;
  v_q[0] = (gw - w * dot) / norm;
  v_q[1] = (gx - x * dot) / norm;
  v_q[2] = (gy - y * dot) / norm;
  v_q[3] = (gz - z * dot) / norm;
}

}  // namespace coko
