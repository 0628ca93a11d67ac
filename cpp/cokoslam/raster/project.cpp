#include "cokoslam/raster/project.hpp"

#include <omp.h>

#include "cokoslam/raster/project_math.hpp"
#include "cokoslam/raster/threads.hpp"

namespace coko::raster {

template <typename scalar_t>
void project_forward(const scalar_t* means, const scalar_t* quats, const scalar_t* scales, int64_t n,
                     const PinholeCamera& cam, double eps2d, scalar_t* means2d, scalar_t* conics, scalar_t* depths,
                     int32_t* radii, int num_threads) {
  num_threads = threads_for(n, 4096, num_threads);
  const CameraConsts<scalar_t> cc(cam, eps2d);
#pragma omp parallel for num_threads(num_threads) schedule(static)
  for (int64_t i = 0; i < n; ++i) {
    ProjectState<scalar_t> st;
    if (project_one(cc, means + 3 * i, quats + 4 * i, scales + 3 * i, st)) {
      means2d[2 * i] = st.mean2d[0];
      means2d[2 * i + 1] = st.mean2d[1];
      for (int k = 0; k < 3; ++k) conics[3 * i + k] = st.conic[k];
      depths[i] = st.t[2];
      radii[i] = st.radius;
    } else {
      means2d[2 * i] = means2d[2 * i + 1] = 0;
      conics[3 * i] = conics[3 * i + 1] = conics[3 * i + 2] = 0;
      depths[i] = 0;
      radii[i] = 0;
    }
  }
}

template void project_forward<float>(const float*, const float*, const float*, int64_t, const PinholeCamera&,
                                     double, float*, float*, float*, int32_t*, int);
template void project_forward<double>(const double*, const double*, const double*, int64_t,
                                      const PinholeCamera&, double, double*, double*, double*, int32_t*, int);

}  // namespace coko::raster
