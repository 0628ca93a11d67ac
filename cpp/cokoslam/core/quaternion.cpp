#include "cokoslam/core/quaternion.hpp"

#include <omp.h>

namespace coko {

template <typename scalar_t>
void quat_to_rotmat(const scalar_t* quats, int64_t n, scalar_t* rotmats, int num_threads) {
  if (num_threads <= 0) num_threads = omp_get_max_threads();
#pragma omp parallel for num_threads(num_threads) schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    scalar_t qn[4];
    quat_to_rotmat_one(quats + 4 * i, rotmats + 9 * i, qn);
  }
}

template void quat_to_rotmat<float>(const float*, int64_t, float*, int);
template void quat_to_rotmat<double>(const double*, int64_t, double*, int);

}  // namespace coko
