#include "cokoslam/core/quaternion.hpp"

#include <cmath>
#include <omp.h>

namespace coko {

template <typename scalar_t>
void quat_to_rotmat(const scalar_t* quats, int64_t n, scalar_t* rotmats, int num_threads) {
  if (num_threads <= 0) num_threads = omp_get_max_threads();
#pragma omp parallel for num_threads(num_threads) schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    const scalar_t* q = quats + 4 * i;
    scalar_t* R = rotmats + 9 * i;
    scalar_t norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (!(norm > scalar_t(0))) {
      for (int k = 0; k < 9; ++k) R[k] = (k % 4 == 0) ? scalar_t(1) : scalar_t(0);
      continue;
    }
    const scalar_t w = q[0] / norm, x = q[1] / norm, y = q[2] / norm, z = q[3] / norm;
    R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
  }
}

template void quat_to_rotmat<float>(const float*, int64_t, float*, int);
template void quat_to_rotmat<double>(const double*, int64_t, double*, int);

}  // namespace coko
