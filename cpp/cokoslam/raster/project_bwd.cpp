// See project.cpp for these options.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math", "no-math-errno", "fp-contract=off")
#pragma GCC diagnostic ignored "-Wpsabi"
#endif
#include <omp.h>

#include <algorithm>
#include <type_traits>

#include "cokoslam/raster/project.hpp"
#include "cokoslam/raster/project_lanes.hpp"
#include "cokoslam/raster/project_math.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"
#include "cokoslam/raster/threads.hpp"

namespace coko::raster {

namespace {

template <typename scalar_t>
struct VjpArgs {
  const scalar_t *means, *quats, *scales;
  const int32_t* radii;
  const scalar_t *v_means2d, *v_conics, *v_depths;
  scalar_t *v_means, *v_quats, *v_scales;
};

template <typename scalar_t>
COKO_INLINE void zero_grads(const VjpArgs<scalar_t>& a, int64_t i) {
  for (int k = 0; k < 3; ++k) a.v_means[3 * i + k] = a.v_scales[3 * i + k] = 0;
  for (int k = 0; k < 4; ++k) a.v_quats[4 * i + k] = 0;
}

template <typename scalar_t>
COKO_INLINE void vjp_one(const CameraConsts<scalar_t>& cc, const VjpArgs<scalar_t>& a, const ProjectState<scalar_t>& st,
                         int64_t i) {
  project_one_vjp(cc, a.scales + 3 * i, st, a.v_means2d + 2 * i, a.v_conics + 3 * i, a.v_depths[i], a.v_means + 3 * i,
                  a.v_quats + 4 * i, a.v_scales + 3 * i);
}

// Gaussians [i0, i1): the forward state recomputed one at a time; radii decide visibility so both
// passes agree exactly.
template <typename scalar_t>
COKO_INLINE void backward_range_scalar(const CameraConsts<scalar_t>& cc, const VjpArgs<scalar_t>& a, int64_t i0,
                                       int64_t i1) {
  for (int64_t i = i0; i < i1; ++i) {
    ProjectState<scalar_t> st;
    if (a.radii[i] > 0 && project_one(cc, a.means + 3 * i, a.quats + 4 * i, a.scales + 3 * i, st))
      vjp_one(cc, a, st, i);
    else
      zero_grads(a, i);
  }
}

// Float Gaussians [i0, i1) L at a time: the state recomputed (project_lanes) and the VJP
// (project_lanes_vjp), the same bits as backward_range_scalar.
template <int L>
COKO_INLINE void backward_range_lanes(const CameraConsts<float>& cc, const VjpArgs<float>& a, int64_t i0,
                                      int64_t i1) {
  using V = typename ProjectLanes<L>::V;
  int64_t i = i0;
  for (; i + L <= i1; i += L) {
    bool any = false;
    for (int l = 0; l < L; ++l) any = any || a.radii[i + l] > 0;
    if (!any) {
      for (int l = 0; l < L; ++l) zero_grads(a, i + l);
      continue;
    }
    ProjectLanes<L> st;
    project_lanes<L>(cc, a.means + 3 * i, a.quats + 4 * i, a.scales + 3 * i, st);
    V v_mean[3], v_quat[4], v_scale[3];
    project_lanes_vjp<L>(cc, a.scales + 3 * i, st, a.v_means2d + 2 * i, a.v_conics + 3 * i, a.v_depths + i, v_mean,
                         v_quat, v_scale);
    for (int l = 0; l < L; ++l) {
      const int64_t g = i + l;
      const bool visible = a.radii[g] > 0 && st.radius[l] > 0;
      for (int k = 0; k < 3; ++k) a.v_means[3 * g + k] = visible ? v_mean[k][l] : 0.0f;
      for (int k = 0; k < 3; ++k) a.v_scales[3 * g + k] = visible ? v_scale[k][l] : 0.0f;
      for (int k = 0; k < 4; ++k) a.v_quats[4 * g + k] = visible ? v_quat[k][l] : 0.0f;
    }
  }
  backward_range_scalar(cc, a, i, i1);
}

COKO_TARGET_AVX2 void backward_range_avx2(const CameraConsts<float>& cc, const VjpArgs<float>& a, int64_t i0,
                                          int64_t i1) {
  backward_range_lanes<kLanes>(cc, a, i0, i1);
}

void backward_range_portable(const CameraConsts<float>& cc, const VjpArgs<float>& a, int64_t i0, int64_t i1) {
  backward_range_lanes<kPortableLanes>(cc, a, i0, i1);
}

}  // namespace

template <typename scalar_t>
void project_backward(const scalar_t* means, const scalar_t* quats, const scalar_t* scales, const int32_t* radii,
                      const scalar_t* v_means2d, const scalar_t* v_conics, const scalar_t* v_depths, int64_t n,
                      const PinholeCamera& cam, double eps2d, scalar_t* v_means, scalar_t* v_quats,
                      scalar_t* v_scales, int num_threads) {
  num_threads = threads_for(n, 4096, num_threads);
  const CameraConsts<scalar_t> cc(cam, eps2d);
  const VjpArgs<scalar_t> a{means, quats, scales, radii, v_means2d, v_conics, v_depths, v_means, v_quats, v_scales};
  constexpr int64_t kBlock = 256;  // as in project_forward
  const int64_t n_blocks = (n + kBlock - 1) / kBlock;
  const bool avx2 = use_avx2();
#pragma omp parallel for num_threads(num_threads) schedule(static)
  for (int64_t b = 0; b < n_blocks; ++b) {
    const int64_t i0 = b * kBlock, i1 = std::min(n, i0 + kBlock);
    if constexpr (std::is_same_v<scalar_t, float>) {
      if (avx2)
        backward_range_avx2(cc, a, i0, i1);
      else
        backward_range_portable(cc, a, i0, i1);
    } else {
      backward_range_scalar(cc, a, i0, i1);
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
