#include "cokoslam/raster/pose_gn.hpp"

#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "cokoslam/raster/composite_alpha.hpp"
#include "cokoslam/raster/threads.hpp"

namespace coko::raster {

namespace {

constexpr int kAcc = 36 + 6 + 2;  // H, g, cost, count

// One Gaussian counted at the current pixel, front to back.
struct Hit {
  int32_t id;  // index into the tile's gathered entries
  double alpha, T;  // its alpha and the transmittance in front of it
  double da_dmx, da_dmy;  // d alpha / d mean2d (0 where alpha is capped)
};

// d(u, v, z) / d xi for a left perturbation X' = X + rho + phi x X, xi = (rho, phi): for a row
// a = d(.)/dX, d(.)/d xi = [a, X x a].
inline void pose_rows(double x, double y, double z, double fx, double fy, double* ju, double* jv, double* jz) {
  const double iz = 1.0 / z;
  const double au[3] = {fx * iz, 0.0, -fx * x * iz * iz};
  const double av[3] = {0.0, fy * iz, -fy * y * iz * iz};
  const double X[3] = {x, y, z};
  auto fill = [&](const double* a, double* j) {
    j[0] = a[0], j[1] = a[1], j[2] = a[2];
    j[3] = X[1] * a[2] - X[2] * a[1];
    j[4] = X[2] * a[0] - X[0] * a[2];
    j[5] = X[0] * a[1] - X[1] * a[0];
  };
  fill(au, ju);
  fill(av, jv);
  jz[0] = 0, jz[1] = 0, jz[2] = 1, jz[3] = y, jz[4] = -x, jz[5] = 0;
}

inline void add_residual(double W, double r, const double* J, double* acc) {
  for (int a = 0; a < 6; ++a) {
    const double wja = W * J[a];
    for (int b = a; b < 6; ++b) acc[6 * a + b] += wja * J[b];
    acc[36 + a] += wja * r;
  }
}

// IRLS weight of rho_huber(r) / huber: 1 / huber inside, 1 / |r| outside.
inline double huber_weight(double r, double huber) { return 1.0 / std::max(huber, std::abs(r)); }
inline double huber_cost(double r, double huber) {
  const double ar = std::abs(r);
  return ar <= huber ? 0.5 * r * r / huber : ar - 0.5 * huber;
}

// A tile's entries gathered in list order (front to back), so that the per-pixel loops read
// contiguous memory: the splats are read in depth order, i.e. at random, and were the kernel's
// main cost as cache misses (as were the pose rows when they sat in one array over all Gaussians).
template <typename S>
struct GNTileEntries {
  static constexpr int kPrefetch = 8;
  std::vector<Splat<S>> sp;  // [count]
  std::vector<double> jac;   // [count * 18]: ju, jv, jz of the entry (pose_rows)
  std::vector<int32_t> spans, row_list;
  std::vector<Hit> hits;
  // Rows whose spans footprint_row_spans computes together: one SSE2 vector of floats.
  static constexpr int kSpanLanes = sizeof(S) == 4 ? 4 : 1;
};

// Not inlined into the parallel region: there `te` is a thread_local, whose address GCC
// re-derived with a __tls_get_addr call at every hit (a profile showed it).
template <typename S>
__attribute__((noinline)) void gn_tile(int64_t t, const BinsView& bins, const Splat<S>* splats, const S* means_cam, const CompositeParams& p,
             const S* gt_rgb, const S* gt_depth, const PoseGNParams& gn, GNTileEntries<S>& te, double* acc) {
  const TileRect rect(t, p);
  const int64_t start = bins.tile_offsets[t];
  const int count = int(bins.tile_offsets[t + 1] - start);
  const int step = std::max(1, gn.pixel_step);
  constexpr int kSpanLanes = GNTileEntries<S>::kSpanLanes;
  constexpr int kMaxRows = 256;  // tile_size <= 256 (RasterSettings), as row_len below
  const int x1 = rect.x0 + rect.w - 1, y1 = rect.y0 + rect.h - 1;
  // Columns each entry covers in each sampled row of the tile (the forward kernel's spans), and per
  // row the entries that cover any of its columns, front to back; the pose rows of every entry
  // that covers a sampled pixel.
  std::vector<int32_t>& spans = te.spans;
  std::vector<int32_t>& row_list = te.row_list;
  spans.resize(size_t(count) * rect.h * 2);
  row_list.resize(size_t(count) * rect.h);
  if (te.sp.size() < size_t(count)) te.sp.resize(count), te.jac.resize(size_t(count) * 18);
  const int32_t* ids = bins.tile_gauss + start;
  int row_len[256] = {};
  for (int j = 0; j < count; ++j) {
    if (j + GNTileEntries<S>::kPrefetch < count) {
      const int32_t ahead = ids[j + GNTileEntries<S>::kPrefetch];
      __builtin_prefetch(splats + ahead);
      __builtin_prefetch(means_cam + 3 * size_t(ahead));
    }
    const int32_t id = ids[j];
    const Splat<S>& s = te.sp[j] = splats[id];
    const int v0 = std::max(int(s.r0), rect.y0), v1 = std::min(int(s.r1), y1);
    bool used = false;
    // The sampled rows (multiples of step) in [v0, v1], kSpanLanes at a time.
    const int vs = (v0 + step - 1) / step * step;
    const int n_rows = v1 >= vs ? (v1 - vs) / step + 1 : 0;
    int32_t lo[kMaxRows + kSpanLanes], hi[kMaxRows + kSpanLanes];
    if (n_rows > 0) footprint_row_spans<S, kSpanLanes>(s, vs, n_rows, rect.x0, x1, lo, hi, step);
    for (int i = 0; i < n_rows; ++i) {
      if (lo[i] > hi[i]) continue;
      const int r = vs + i * step - rect.y0;
      const size_t k = size_t(r) * count + row_len[r]++;
      row_list[k] = j;
      spans[2 * k] = lo[i], spans[2 * k + 1] = hi[i];
      used = true;
    }
    if (used) {
      double* J = te.jac.data() + size_t(j) * 18;
      const S* X = means_cam + 3 * size_t(id);
      pose_rows(double(X[0]), double(X[1]), double(X[2]), gn.fx, gn.fy, J, J + 6, J + 12);
    }
  }
  const Splat<S>* tile_sp = te.sp.data();
  if (te.hits.size() < size_t(count)) te.hits.resize(count);  // a pixel hits each entry at most once
  Hit* const hits = te.hits.data();
  // The shared rule (composite_alpha.hpp) in float64 even for float32 inputs (the sums run over
  // many pixels): for float32 the alphas are the float64 ones of the same splats, equal to the
  // forward's up to float32 rounding, not bit for bit.
  const AlphaRule<double> rule(p);
  // The sampled pixels: rows and columns that are multiples of step.
  const int v_first = (rect.y0 + step - 1) / step * step, u_first = (rect.x0 + step - 1) / step * step;
  for (int v = v_first; v <= y1; v += step) {
    const int r = v - rect.y0;
    for (int u = u_first; u <= x1; u += step) {
      int n_hits = 0;
      double T = 1.0;
      const size_t base = size_t(r) * count;
      for (int q = 0; q < row_len[r]; ++q) {
        const int32_t* sj = spans.data() + 2 * (base + q);
        if (u < sj[0] || u > sj[1]) continue;
        const int32_t id = row_list[base + q];  // local: into tile_sp and te.jac
        const Splat<S>& e = tile_sp[id];
        const double dx = double(u) - double(e.mx), dy = double(v) - double(e.my);
        const PixelAlpha<double, 1> pa = rule.eval<1>(double(e.a), double(e.b), double(e.c), double(e.op), dx, dy);
        const bool capped = !(pa.og < rule.alpha_max);
        const double alpha = pa.alpha;
        if (!rule.counts(alpha)) continue;  // alpha is never NaN (the cap catches og = NaN)
        const double t_next = rule.next_T(T, alpha);
        if (rule.stops(t_next)) break;
        const double ka = capped ? 0.0 : alpha;
        hits[n_hits++] = {id, alpha, T, ka * (double(e.a) * dx + double(e.b) * dy), ka * (double(e.c) * dy + double(e.b) * dx)};
        T = t_next;
      }
      if (n_hits == 0) continue;
      const double A = 1.0 - T;
      const double wa = gn.alpha_power > 0 ? std::pow(A, gn.alpha_power) : 1.0;
      if (!(wa > 0)) continue;
      const int64_t pix = int64_t(v) * p.width + u;
      // Back to front: suffix sums give d(C, D) / d alpha_i; accumulate the pose Jacobian rows.
      double SC[3] = {T * p.background[0], T * p.background[1], T * p.background[2]}, SD = 0.0;
      double C[3] = {SC[0], SC[1], SC[2]}, D = 0.0;
      double Jc[3][6] = {}, Jd[6] = {};
      for (const Hit* it = hits + n_hits - 1; it >= hits; --it) {
        const Splat<S>& e = tile_sp[it->id];
        const double* J = te.jac.data() + size_t(it->id) * 18;  // ju, jv, jz
        const double inv = 1.0 / (1.0 - it->alpha);
        const double col[3] = {double(e.cr), double(e.cg), double(e.cb)};
        const double z = double(e.z), w = it->alpha * it->T;
        double gvec[6];
        for (int a = 0; a < 6; ++a) gvec[a] = it->da_dmx * J[a] + it->da_dmy * J[6 + a];
        for (int k = 0; k < 3; ++k) {
          const double dc = it->T * col[k] - SC[k] * inv;
          for (int a = 0; a < 6; ++a) Jc[k][a] += dc * gvec[a];
        }
        const double dd = it->T * z - SD * inv;
        for (int a = 0; a < 6; ++a) Jd[a] += dd * gvec[a] + w * J[12 + a];
        for (int k = 0; k < 3; ++k) SC[k] += col[k] * w, C[k] += col[k] * w;
        SD += z * w, D += z * w;
      }
      const double dgt = double(gt_depth[pix]);
      if (!gn.color_needs_depth || dgt > 0) {
        for (int k = 0; k < 3; ++k) {
          const double rc = C[k] - double(gt_rgb[3 * pix + k]);
          add_residual(wa * gn.w_color * huber_weight(rc, gn.huber_color), rc, Jc[k], acc);
          acc[42] += wa * gn.w_color * huber_cost(rc, gn.huber_color);
          acc[43] += 1;
        }
      }
      if (dgt > 0) {
        const double rd = D - dgt;
        if (std::abs(rd) < gn.depth_outlier) {
          add_residual(wa * gn.w_depth * huber_weight(rd, gn.huber_depth), rd, Jd, acc);
          acc[42] += wa * gn.w_depth * huber_cost(rd, gn.huber_depth);
          acc[43] += 1;
        }
      }
    }
  }
}

}  // namespace

template <typename S>
void pose_normal_equations(const S* means_cam, const S* means2d, const S* conics, const S* opacities, const S* colors,
                           const S* depths, const int32_t* radii, int64_t n, const BinsView& bins,
                           const CompositeParams& p, const S* gt_rgb, const S* gt_depth, const PoseGNParams& gn,
                           double* out_H, double* out_g, double* out_cost, int64_t* out_count, int num_threads) {
  std::vector<Splat<S>>& splats = reusable_buffer<Splat<S>, 2>();
  make_splats(means2d, conics, opacities, colors, depths, radii, n, p, num_threads, splats);
  const int64_t n_tiles = int64_t(tiles_x(p)) * tiles_y(p);
  // Per-tile sums, added in tile order afterwards: the result does not depend on the schedule.
  std::vector<double> tile_acc(size_t(n_tiles) * kAcc, 0.0);
#pragma omp parallel num_threads(threads_for(bins.n_isect, 2048, num_threads))
  {
    thread_local GNTileEntries<S> entries;
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < n_tiles; ++t)
      gn_tile(t, bins, splats.data(), means_cam, p, gt_rgb, gt_depth, gn, entries, tile_acc.data() + t * kAcc);
  }
  double total[kAcc] = {};
  for (int64_t t = 0; t < n_tiles; ++t)
    for (int k = 0; k < kAcc; ++k) total[k] += tile_acc[size_t(t) * kAcc + k];
  for (int a = 0; a < 6; ++a)
    for (int b = 0; b < 6; ++b) out_H[6 * a + b] = a <= b ? total[6 * a + b] : total[6 * b + a];
  for (int a = 0; a < 6; ++a) out_g[a] = total[36 + a];
  out_cost[0] = total[42];
  out_count[0] = int64_t(total[43]);
}

template void pose_normal_equations<float>(const float*, const float*, const float*, const float*, const float*,
                                           const float*, const int32_t*, int64_t, const BinsView&,
                                           const CompositeParams&, const float*, const float*, const PoseGNParams&,
                                           double*, double*, double*, int64_t*, int);
template void pose_normal_equations<double>(const double*, const double*, const double*, const double*,
                                            const double*, const double*, const int32_t*, int64_t, const BinsView&,
                                            const CompositeParams&, const double*, const double*,
                                            const PoseGNParams&, double*, double*, double*, int64_t*, int);

}  // namespace coko::raster
