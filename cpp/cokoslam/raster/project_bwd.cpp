#include <omp.h>

#include "cokoslam/raster/project.hpp"
#include "cokoslam/raster/project_math.hpp"
#include "cokoslam/raster/threads.hpp"

namespace coko::raster {

template <typename scalar_t>
void project_backward(const scalar_t* means, const scalar_t* quats, const scalar_t* scales, const int32_t* radii,
                      const scalar_t* v_means2d, const scalar_t* v_conics, const scalar_t* v_depths, int64_t n,
                      const PinholeCamera& cam, double eps2d, scalar_t* v_means, scalar_t* v_quats,
                      scalar_t* v_scales, int num_threads) {
  num_threads = threads_for(n, 4096, num_threads);
  const CameraConsts<scalar_t> cc(cam, eps2d);
#pragma omp parallel for num_threads(num_threads) schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    ProjectState<scalar_t> st;
    // Recompute the forward state; radii decide visibility so both passes agree exactly.
    if (radii[i] > 0 && project_one(cc, means + 3 * i, quats + 4 * i, scales + 3 * i, st)) {
      project_one_vjp(cc, scales + 3 * i, st, v_means2d + 2 * i, v_conics + 3 * i, v_depths[i], v_means + 3 * i,
                      v_quats + 4 * i, v_scales + 3 * i);
    } else {
      for (int k = 0; k < 3; ++k) v_means[3 * i + k] = v_scales[3 * i + k] = 0;
      for (int k = 0; k < 4; ++k) v_quats[4 * i + k] = 0;
    }
  }
}

template void project_backward<float>(const float*, const float*, const float*, const int32_t*, const float*,
                                      const float*, const float*, int64_t, const PinholeCamera&, double, float*,
                                      float*, float*, int);
template void project_backward<double>(const double*, const double*, const double*, const int32_t*,
                                       const double*, const double*, const double*, int64_t, const PinholeCamera&,
                                       double, double*, double*, double*, int);

}  // namespace coko::raster
