// See rasterize_fwd.cpp for these options; fp-contract=off keeps the float lanes bitwise equal to
// project_one (and so to the Python twin) whatever the target.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math", "no-math-errno", "fp-contract=off")
#pragma GCC diagnostic ignored "-Wpsabi"
#endif
#include "cokoslam/raster/project.hpp"

#include <omp.h>

#include <algorithm>
#include <type_traits>

#include "cokoslam/raster/project_lanes.hpp"
#include "cokoslam/raster/project_math.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"
#include "cokoslam/raster/threads.hpp"

namespace coko::raster {

namespace {

template <typename scalar_t>
COKO_INLINE void write_one(const ProjectState<scalar_t>& st, bool visible, int64_t i, scalar_t* means2d,
                           scalar_t* conics, scalar_t* depths, int32_t* radii) {
  means2d[2 * i] = visible ? st.mean2d[0] : scalar_t(0);
  means2d[2 * i + 1] = visible ? st.mean2d[1] : scalar_t(0);
  for (int k = 0; k < 3; ++k) conics[3 * i + k] = visible ? st.conic[k] : scalar_t(0);
  depths[i] = visible ? st.t[2] : scalar_t(0);
  radii[i] = visible ? st.radius : 0;
}

// Gaussians [i0, i1) one at a time.
template <typename scalar_t>
COKO_INLINE void project_range_scalar(const CameraConsts<scalar_t>& cc, const scalar_t* means, const scalar_t* quats,
                                      const scalar_t* scales, int64_t i0, int64_t i1, scalar_t* means2d,
                                      scalar_t* conics, scalar_t* depths, int32_t* radii) {
  for (int64_t i = i0; i < i1; ++i) {
    ProjectState<scalar_t> st;
    const bool visible = project_one(cc, means + 3 * i, quats + 4 * i, scales + 3 * i, st);
    write_one(st, visible, i, means2d, conics, depths, radii);
  }
}

// Float Gaussians [i0, i1) L at a time (the same bits as project_range_scalar).
template <int L>
COKO_INLINE void project_range_lanes(const CameraConsts<float>& cc, const float* means, const float* quats,
                                     const float* scales, int64_t i0, int64_t i1, float* means2d, float* conics,
                                     float* depths, int32_t* radii) {
  int64_t i = i0;
  for (; i + L <= i1; i += L) {
    ProjectLanes<L> st;
    project_lanes<L>(cc, means + 3 * i, quats + 4 * i, scales + 3 * i, st);
    for (int l = 0; l < L; ++l) {
      const bool visible = st.radius[l] > 0;
      means2d[2 * (i + l)] = visible ? st.mean2d[0][l] : 0.0f;
      means2d[2 * (i + l) + 1] = visible ? st.mean2d[1][l] : 0.0f;
      for (int k = 0; k < 3; ++k) conics[3 * (i + l) + k] = visible ? st.conic[k][l] : 0.0f;
      depths[i + l] = visible ? st.t[2][l] : 0.0f;
      radii[i + l] = st.radius[l];
    }
  }
  project_range_scalar(cc, means, quats, scales, i, i1, means2d, conics, depths, radii);
}

COKO_TARGET_AVX2 void project_range_avx2(const CameraConsts<float>& cc, const float* means, const float* quats,
                                         const float* scales, int64_t i0, int64_t i1, float* means2d,
                                         float* conics, float* depths, int32_t* radii) {
  project_range_lanes<kLanes>(cc, means, quats, scales, i0, i1, means2d, conics, depths, radii);
}

void project_range_portable(const CameraConsts<float>& cc, const float* means, const float* quats,
                            const float* scales, int64_t i0, int64_t i1, float* means2d, float* conics,
                            float* depths, int32_t* radii) {
  project_range_lanes<kPortableLanes>(cc, means, quats, scales, i0, i1, means2d, conics, depths, radii);
}

}  // namespace

template <typename scalar_t>
void project_forward(const scalar_t* means, const scalar_t* quats, const scalar_t* scales, int64_t n,
                     const PinholeCamera& cam, double eps2d, scalar_t* means2d, scalar_t* conics, scalar_t* depths,
                     int32_t* radii, int num_threads) {
  num_threads = threads_for(n, 4096, num_threads);
  const CameraConsts<scalar_t> cc(cam, eps2d);
  // Blocks of 256 Gaussians (a multiple of every lane count), statically shared by the threads.
  constexpr int64_t kBlock = 256;
  const int64_t n_blocks = (n + kBlock - 1) / kBlock;
  const bool avx2 = use_avx2();
#pragma omp parallel for num_threads(num_threads) schedule(static)
  for (int64_t b = 0; b < n_blocks; ++b) {
    const int64_t i0 = b * kBlock, i1 = std::min(n, i0 + kBlock);
    if constexpr (std::is_same_v<scalar_t, float>) {
      if (avx2)
        project_range_avx2(cc, means, quats, scales, i0, i1, means2d, conics, depths, radii);
      else
        project_range_portable(cc, means, quats, scales, i0, i1, means2d, conics, depths, radii);
    } else {
      project_range_scalar(cc, means, quats, scales, i0, i1, means2d, conics, depths, radii);
    }
  }
}

template void project_forward<float>(const float*, const float*, const float*, int64_t, const PinholeCamera&,
                                     double, float*, float*, float*, int32_t*, int);
template void project_forward<double>(const double*, const double*, const double*, int64_t,
                                      const PinholeCamera&, double, double*, double*, double*, int32_t*, int);

}  // namespace coko::raster
