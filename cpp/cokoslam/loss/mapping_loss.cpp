// Mapping loss (mapping_loss.hpp): L1 colour + SSIM + L1 depth, value and gradient in one call.
//
// The SSIM's five local moments per channel (x, y, x^2, y^2, xy) are filtered by the separable
// window: a row pass (11 taps along x) into a ring of the last 11 row-filtered rows, then a column
// pass (11 taps along y) over the ring. The SSIM gradient is the adjoint of that: the per-pixel
// partials dL/dmu_x, dL/dE[x^2], dL/dE[xy] are filtered by the same (symmetric, zero-padded)
// window and combined as dL/dx = F(dmu) + 2 x F(dxx) + y F(dxy). Each OpenMP thread streams a
// contiguous band of rows, re-filtering the 5 halo rows above and below its band, so no value
// depends on the band boundaries. The portable build (SSE2) and an AVX2 build of the band kernels run
// the same IEEE operations (no FMA), so both give the same bits.
#include "cokoslam/loss/mapping_loss.hpp"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <initializer_list>
#include <limits>
#include <stdexcept>
#include <vector>

#include "cokoslam/raster/simd_dispatch.hpp"
#include "cokoslam/raster/threads.hpp"

namespace coko::loss {
namespace {

constexpr int K = kSsimWindow;
constexpr int R = K / 2;
constexpr int kMomentPlanes = 15;  // per channel: x, y, x^2, y^2, xy
constexpr int kGradPlanes = 9;     // per channel: dL/dmu_x, dL/dE[x^2], dL/dE[xy]
constexpr int64_t kMinPixelsPerThread = 4096;

template <typename S>
struct Problem {
  const S* rgb;
  const S* depth;
  const S* rgb_gt;
  const S* depth_gt;
  int64_t h, w;
  S g[K];        // 1D window
  S k_ssim;      // dL/dSSIM_map(p) for every p: -lambda_c rho / (3 h w)
  S k_color;     // lambda_c (1 - rho) / (3 n)
  S k_depth;     // lambda_d / n
  S c1, c2;
  bool ssim;     // rho > 0
  bool grad;
  S* grad_rgb;   // [h, w, 3] or null
  S* grad_depth; // [h, w] or null
  S* gmaps;      // [9, h, w + 2R] SSIM partials, rows padded with R zeros each side (when ssim && grad)
  double* row_ssim;   // [h] per-row sums of the SSIM map (3 channels)
  double* row_color;  // [h] per-row masked colour L1 sums
  double* row_depth;  // [h] per-row masked depth L1 sums
};

// Per-thread buffers: zero-padded input lines, the ring of row-filtered rows, filtered output rows.
template <typename S>
struct Scratch {
  std::vector<S> line, ring, out, tmp, zeros;
  void size_for(int planes, int64_t w) {
    line.assign(size_t(planes) * size_t(w + 2 * R), S(0));  // the borders stay zero
    ring.resize(size_t(planes) * K * size_t(w));
    out.resize(size_t(planes) * size_t(w));
    tmp.resize(2 * size_t(w));
    zeros.assign(size_t(w), S(0));
  }
};

template <typename S>
COKO_INLINE S sgn(S v) {
  return S(v > S(0)) - S(v < S(0));
}

// A fixed-order sum in double (four interleaved partial sums).
template <typename S>
COKO_INLINE double sum_line(const S* v, int64_t n) {
  double a0 = 0, a1 = 0, a2 = 0, a3 = 0;
  int64_t i = 0;
  for (; i + 4 <= n; i += 4) {
    a0 += double(v[i]), a1 += double(v[i + 1]), a2 += double(v[i + 2]), a3 += double(v[i + 3]);
  }
  for (; i < n; ++i) a0 += double(v[i]);
  return (a0 + a1) + (a2 + a3);
}

// out[x] = sum_t g[t] in[x + t] for a row `in` padded with R zeros on each side.
template <typename S>
COKO_INLINE void filter_row(const S* __restrict g, const S* __restrict in, S* __restrict out, int64_t w) {
  for (int64_t x = 0; x < w; ++x) {
    S acc = g[0] * in[x];
#pragma GCC unroll 16
    for (int t = 1; t < K; ++t) acc += g[t] * in[x + t];
    out[x] = acc;
  }
}

// out[x] = sum_t g[t] rows[t][x]: the column pass over the K row-filtered rows y - R .. y + R.
template <typename S>
COKO_INLINE void filter_col(const S* __restrict g, const S* const* rows, int64_t w, S* __restrict out) {
  const S* __restrict r0 = rows[0];
  const S* __restrict r1 = rows[1];
  const S* __restrict r2 = rows[2];
  const S* __restrict r3 = rows[3];
  const S* __restrict r4 = rows[4];
  const S* __restrict r5 = rows[5];
  const S* __restrict r6 = rows[6];
  const S* __restrict r7 = rows[7];
  const S* __restrict r8 = rows[8];
  const S* __restrict r9 = rows[9];
  const S* __restrict r10 = rows[10];
  static_assert(K == 11, "filter_col is written out for 11 taps");
  const S g0 = g[0], g1 = g[1], g2 = g[2], g3 = g[3], g4 = g[4], g5 = g[5], g6 = g[6], g7 = g[7], g8 = g[8],
          g9 = g[9], g10 = g[10];
  for (int64_t x = 0; x < w; ++x) {
    S acc = g0 * r0[x];
    acc += g1 * r1[x];
    acc += g2 * r2[x];
    acc += g3 * r3[x];
    acc += g4 * r4[x];
    acc += g5 * r5[x];
    acc += g6 * r6[x];
    acc += g7 * r7[x];
    acc += g8 * r8[x];
    acc += g9 * r9[x];
    acc += g10 * r10[x];
    out[x] = acc;
  }
}

// The ring rows of the window around output row y (rows outside the image read `zeros`).
template <typename S>
COKO_INLINE void window_rows(const S* plane_ring, const S* zeros, int64_t y, int64_t h, int64_t w, const S** rows) {
  for (int t = 0; t < K; ++t) {
    const int64_t r = y - R + t;
    rows[t] = (r < 0 || r >= h) ? zeros : plane_ring + (r % K) * w;
  }
}

// The five moment inputs x, y, x^2, y^2, xy of one channel (a, b: channel c of an interleaved RGB
// row) into five padded lines `lw` apart.
template <typename S>
COKO_INLINE void moment_inputs(const S* __restrict a, const S* __restrict b, S* __restrict lx, int64_t lw,
                               int64_t w) {
  S* __restrict ly = lx + lw;
  S* __restrict lxx = ly + lw;
  S* __restrict lyy = lxx + lw;
  S* __restrict lxy = lyy + lw;
  for (int64_t x = 0; x < w; ++x) {
    const S X = a[3 * x], Y = b[3 * x];
    lx[x] = X, ly[x] = Y, lxx[x] = X * X, lyy[x] = Y * Y, lxy[x] = X * Y;
  }
}

// The SSIM map of one row and channel from its local moments (the order of operations of
// cokoslam.evaluation.image._ssim_from_moments).
template <typename S>
COKO_INLINE void ssim_line(const S* __restrict mx, const S* __restrict my, const S* __restrict exx,
                           const S* __restrict eyy, const S* __restrict exy, S c1, S c2, int64_t w,
                           S* __restrict out) {
  for (int64_t x = 0; x < w; ++x) {
    const S mx2 = mx[x] * mx[x], my2 = my[x] * my[x], mxy = mx[x] * my[x];
    const S a2 = S(2) * (exy[x] - mxy) + c2, b2 = (exx[x] - mx2) + (eyy[x] - my2) + c2;
    const S a1 = S(2) * mxy + c1, b1 = mx2 + my2 + c1;
    out[x] = (a1 / b1) * (a2 / b2);
  }
}

// ssim_line plus k times the partials of the SSIM map w.r.t. mu_x, E[x^2], E[xy]. With
// SSIM = a1 a2 / (b1 b2): d/dmu_x = 2 [mu_y (a2 - a1) + mu_x SSIM (b1 - b2)] / (b1 b2),
// d/dE[x^2] = -SSIM / b2, d/dE[xy] = 2 a1 / (b1 b2).
template <typename S>
COKO_INLINE void ssim_line_grad(const S* __restrict mx, const S* __restrict my, const S* __restrict exx,
                                const S* __restrict eyy, const S* __restrict exy, S c1, S c2, S k, int64_t w,
                                S* __restrict out, S* __restrict gm, S* __restrict ge, S* __restrict gxy) {
  for (int64_t x = 0; x < w; ++x) {
    const S mx2 = mx[x] * mx[x], my2 = my[x] * my[x], mxy = mx[x] * my[x];
    const S a2 = S(2) * (exy[x] - mxy) + c2, b2 = (exx[x] - mx2) + (eyy[x] - my2) + c2;
    const S a1 = S(2) * mxy + c1, b1 = mx2 + my2 + c1;
    const S ssim = (a1 / b1) * (a2 / b2);
    out[x] = ssim;
    const S q = k / (b1 * b2);
    gm[x] = S(2) * q * (my[x] * (a2 - a1) + mx[x] * ssim * (b1 - b2));
    ge[x] = -k * ssim / b2;
    gxy[x] = S(2) * q * a1;
  }
}

// Per pixel of one row: the masked colour L1 summed over channels (tc) and the masked depth L1 (td).
template <typename S>
COKO_INLINE void l1_line(const S* __restrict a, const S* __restrict b, const S* __restrict d,
                         const S* __restrict dg, int64_t w, S* __restrict tc, S* __restrict td) {
  for (int64_t x = 0; x < w; ++x) {
    const S m = S(dg[x] > S(0));
    const S col = (std::fabs(a[3 * x] - b[3 * x]) + std::fabs(a[3 * x + 1] - b[3 * x + 1])) +
                  std::fabs(a[3 * x + 2] - b[3 * x + 2]);
    tc[x] = col * m;
    td[x] = std::fabs(d[x] - dg[x]) * m;
  }
}

// out[x * stride] = k mask(x) sign(v[x * stride] - v_gt[x * stride]): the gradient of a masked L1.
template <typename S>
COKO_INLINE void l1_grad_line(const S* __restrict v, const S* __restrict dg, const S* __restrict v_gt, S k,
                              int64_t w, S* __restrict out, int stride = 3) {
  for (int64_t x = 0; x < w; ++x) {
    const S km = dg[x] > S(0) ? k : S(0);
    out[stride * x] = km * sgn(v[stride * x] - v_gt[stride * x]);
  }
}
template <typename S>
COKO_INLINE void l1_grad_line(const S* __restrict d, const S* __restrict dg, S k, int /*unit stride*/, int64_t w,
                              S* __restrict out) {
  for (int64_t x = 0; x < w; ++x) {
    const S km = dg[x] > S(0) ? k : S(0);
    out[x] = km * sgn(d[x] - dg[x]);
  }
}

// One channel of a colour-gradient row: the filtered SSIM partials F(dmu) + 2 x F(dxx) + y F(dxy)
// plus the L1 part (a, b, out: channel c of interleaved RGB rows).
template <typename S>
COKO_INLINE void combine_line(const S* __restrict a, const S* __restrict b, const S* __restrict dg,
                              const S* __restrict fm, const S* __restrict fe, const S* __restrict fxy, S kc,
                              int64_t w, S* __restrict out) {
  for (int64_t x = 0; x < w; ++x) {
    const S X = a[3 * x], Y = b[3 * x];
    const S km = dg[x] > S(0) ? kc : S(0);
    out[3 * x] = (fm[x] + S(2) * X * fe[x] + Y * fxy[x]) + km * sgn(X - Y);
  }
}

// Rows [y0, y1): SSIM map sums and partials (when p.ssim), L1 sums, the depth gradient, and the
// colour gradient when there is no SSIM term.
template <typename S>
COKO_INLINE void forward_rows(const Problem<S>& p, int64_t y0, int64_t y1, Scratch<S>& s) {
  const int64_t h = p.h, w = p.w, lw = w + 2 * R;
  S* const line = s.line.data();
  S* const ring = s.ring.data();
  S* const mom = s.out.data();
  S* __restrict const tmp = s.tmp.data();
  const S c1 = p.c1, c2 = p.c2, k_ssim = p.k_ssim;
  int64_t next = std::max<int64_t>(0, y0 - R);  // next row to row-filter into the ring
  for (int64_t y = y0; y < y1; ++y) {
    if (p.ssim) {
      for (const int64_t last = std::min<int64_t>(h - 1, y + R); next <= last; ++next) {
        const S* __restrict a = p.rgb + next * w * 3;
        const S* __restrict b = p.rgb_gt + next * w * 3;
        for (int c = 0; c < 3; ++c) moment_inputs(a + c, b + c, line + (5 * c) * lw + R, lw, w);
        const int64_t slot = next % K;
        for (int k = 0; k < kMomentPlanes; ++k) filter_row(p.g, line + k * lw, ring + (k * K + slot) * w, w);
      }
      for (int k = 0; k < kMomentPlanes; ++k) {
        const S* rows[K];
        window_rows(ring + k * K * w, s.zeros.data(), y, h, w, rows);
        filter_col(p.g, rows, w, mom + k * w);
      }
      double acc = 0;
      for (int c = 0; c < 3; ++c) {
        const S* __restrict mx = mom + (5 * c) * w;
        const S* __restrict my = mx + w;
        const S* __restrict exx = my + w;
        const S* __restrict eyy = exx + w;
        const S* __restrict exy = eyy + w;
        if (p.grad) {
          S* const gm = p.gmaps + ((3 * c) * h + y) * lw;
          S* const ge = gm + h * lw;
          S* const gxy = ge + h * lw;
          for (S* row : {gm, ge, gxy}) std::fill_n(row, R, S(0)), std::fill_n(row + R + w, R, S(0));
          ssim_line_grad(mx, my, exx, eyy, exy, c1, c2, k_ssim, w, tmp, gm + R, ge + R, gxy + R);
        } else {
          ssim_line(mx, my, exx, eyy, exy, c1, c2, w, tmp);
        }
        acc += sum_line(tmp, w);
      }
      p.row_ssim[y] = acc;
    }

    const S* __restrict a = p.rgb + y * w * 3;
    const S* __restrict b = p.rgb_gt + y * w * 3;
    const S* __restrict d = p.depth + y * w;
    const S* __restrict dg = p.depth_gt + y * w;
    l1_line(a, b, d, dg, w, tmp, tmp + w);
    p.row_color[y] = sum_line(tmp, w);
    p.row_depth[y] = sum_line(tmp + w, w);
    if (p.grad) {
      l1_grad_line(d, dg, p.k_depth, 1, w, p.grad_depth + y * w);
      if (!p.ssim)
        for (int c = 0; c < 3; ++c) l1_grad_line(a + c, dg, b + c, p.k_color, w, p.grad_rgb + y * w * 3 + c);
    }
  }
}

// Rows [y0, y1) of the colour gradient when there is an SSIM term: the filtered partials plus the L1 part.
template <typename S>
COKO_INLINE void backward_rows(const Problem<S>& p, int64_t y0, int64_t y1, Scratch<S>& s) {
  const int64_t h = p.h, w = p.w, lw = w + 2 * R;
  S* const ring = s.ring.data();
  S* const f = s.out.data();
  const S kc = p.k_color;
  int64_t next = std::max<int64_t>(0, y0 - R);
  for (int64_t y = y0; y < y1; ++y) {
    for (const int64_t last = std::min<int64_t>(h - 1, y + R); next <= last; ++next) {
      const int64_t slot = next % K;
      for (int j = 0; j < kGradPlanes; ++j) filter_row(p.g, p.gmaps + (j * h + next) * lw, ring + (j * K + slot) * w, w);
    }
    for (int j = 0; j < kGradPlanes; ++j) {
      const S* rows[K];
      window_rows(ring + j * K * w, s.zeros.data(), y, h, w, rows);
      filter_col(p.g, rows, w, f + j * w);
    }
    const S* __restrict a = p.rgb + y * w * 3;
    const S* __restrict b = p.rgb_gt + y * w * 3;
    const S* __restrict dg = p.depth_gt + y * w;
    S* __restrict out = p.grad_rgb + y * w * 3;
    for (int c = 0; c < 3; ++c) {
      const S* __restrict fm = f + (3 * c) * w;
      const S* __restrict fe = fm + w;
      const S* __restrict fxy = fe + w;
      combine_line(a + c, b + c, dg, fm, fe, fxy, kc, w, out + c);
    }
  }
}

template <typename S>
using RowsFn = void (*)(const Problem<S>&, int64_t, int64_t, Scratch<S>&);

template <typename S>
void forward_rows_generic(const Problem<S>& p, int64_t y0, int64_t y1, Scratch<S>& s) {
  forward_rows<S>(p, y0, y1, s);
}
template <typename S>
void backward_rows_generic(const Problem<S>& p, int64_t y0, int64_t y1, Scratch<S>& s) {
  backward_rows<S>(p, y0, y1, s);
}
COKO_TARGET_AVX2 void forward_rows_avx2(const Problem<float>& p, int64_t y0, int64_t y1, Scratch<float>& s) {
  forward_rows<float>(p, y0, y1, s);
}
COKO_TARGET_AVX2 void forward_rows_avx2(const Problem<double>& p, int64_t y0, int64_t y1, Scratch<double>& s) {
  forward_rows<double>(p, y0, y1, s);
}
COKO_TARGET_AVX2 void backward_rows_avx2(const Problem<float>& p, int64_t y0, int64_t y1, Scratch<float>& s) {
  backward_rows<float>(p, y0, y1, s);
}
COKO_TARGET_AVX2 void backward_rows_avx2(const Problem<double>& p, int64_t y0, int64_t y1, Scratch<double>& s) {
  backward_rows<double>(p, y0, y1, s);
}

template <typename S>
std::vector<S>& reusable(int which) {
  thread_local std::vector<S> buffers[2];
  return buffers[which];
}

}  // namespace

template <typename S>
void ssim_window(S* taps) {
  double g[K];
  double sum = 0;
  for (int i = 0; i < K; ++i) {
    const double x = double(i) - (K - 1) / 2.0;
    g[i] = std::exp(-(x * x) / (2 * kSsimSigma * kSsimSigma));
    sum += g[i];
  }
  for (int i = 0; i < K; ++i) taps[i] = S(g[i] / sum);
}

template <typename S>
MappingLossValue mapping_loss(const S* rgb, const S* depth, const S* rgb_gt, const S* depth_gt, int64_t height,
                              int64_t width, const MappingLossWeights& weights, S* grad_rgb, S* grad_depth,
                              int num_threads) {
  if (height < 1 || width < 1) throw std::invalid_argument("mapping_loss: the image must have at least one pixel");
  const int64_t h = height, w = width, n_pix = h * w;
  int64_t valid = 0;
  for (int64_t i = 0; i < n_pix; ++i) valid += depth_gt[i] > S(0);
  const double n = double(std::max<int64_t>(valid, 1));

  Problem<S> p{};
  p.rgb = rgb, p.depth = depth, p.rgb_gt = rgb_gt, p.depth_gt = depth_gt;
  p.h = h, p.w = w;
  ssim_window(p.g);
  p.ssim = weights.rho > 0;
  p.grad = grad_rgb != nullptr && grad_depth != nullptr;
  p.k_ssim = S(-weights.lambda_c * weights.rho / (3.0 * double(n_pix)));
  p.k_color = S(weights.lambda_c * (1.0 - weights.rho) / (3.0 * n));
  p.k_depth = S(weights.lambda_d / n);
  p.c1 = S(kSsimC1), p.c2 = S(kSsimC2);
  p.grad_rgb = grad_rgb, p.grad_depth = grad_depth;
  std::vector<double> rows(3 * size_t(h), 0.0);
  p.row_ssim = rows.data(), p.row_color = rows.data() + h, p.row_depth = rows.data() + 2 * h;
  std::vector<S>& gmaps = reusable<S>(0);
  if (p.ssim && p.grad) {
    gmaps.resize(size_t(kGradPlanes) * size_t(h) * size_t(w + 2 * R));
    p.gmaps = gmaps.data();
  }

  RowsFn<S> fwd = &forward_rows_generic<S>, bwd = &backward_rows_generic<S>;
  if (raster::use_avx2()) {
    fwd = static_cast<RowsFn<S>>(&forward_rows_avx2);
    bwd = static_cast<RowsFn<S>>(&backward_rows_avx2);
  }
#pragma omp parallel num_threads(raster::threads_for(n_pix, kMinPixelsPerThread, num_threads))
  {
    thread_local Scratch<S> scratch;  // reused across calls (OpenMP threads persist)
    const int64_t team = omp_get_num_threads(), tid = omp_get_thread_num();
    const int64_t y0 = h * tid / team, y1 = h * (tid + 1) / team;
    scratch.size_for(kMomentPlanes, w);
    fwd(p, y0, y1, scratch);
    if (p.ssim && p.grad) {
#pragma omp barrier
      scratch.size_for(kGradPlanes, w);
      bwd(p, y0, y1, scratch);
    }
  }

  double sum_ssim = 0, sum_color = 0, sum_depth = 0;
  for (int64_t y = 0; y < h; ++y) sum_ssim += p.row_ssim[y], sum_color += p.row_color[y], sum_depth += p.row_depth[y];
  MappingLossValue v{};
  v.valid = valid;
  v.l1_color = sum_color / (3.0 * n);
  v.l1_depth = sum_depth / n;
  v.ssim = p.ssim ? sum_ssim / (3.0 * double(n_pix)) : std::numeric_limits<double>::quiet_NaN();
  const double color = (1.0 - weights.rho) * v.l1_color + (p.ssim ? weights.rho * (1.0 - v.ssim) : 0.0);
  v.loss = weights.lambda_c * color + weights.lambda_d * v.l1_depth;
  return v;
}

template void ssim_window<float>(float*);
template void ssim_window<double>(double*);
template MappingLossValue mapping_loss<float>(const float*, const float*, const float*, const float*, int64_t,
                                              int64_t, const MappingLossWeights&, float*, float*, int);
template MappingLossValue mapping_loss<double>(const double*, const double*, const double*, const double*, int64_t,
                                               int64_t, const MappingLossWeights&, double*, double*, int);

}  // namespace coko::loss
