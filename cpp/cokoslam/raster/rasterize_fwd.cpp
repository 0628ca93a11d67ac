// no-math-errno makes each lane's sqrt one instruction (lanes.hpp), no-trapping-math lets GCC
// keep the scalar float64 selects branch-free. Neither option changes a computed value (FP
// exception flags and errno are never read). fp-contract=off: multiply-adds are fused only where
// the source says so (mul_add), identically in the forward and the backward kernel. The pragma
// comes first so that every inline function of this file sees the same setting.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-trapping-math", "no-math-errno", "fp-contract=off")
// 32-byte lane vectors in the portable build draw ABI notes; they never cross an ABI boundary.
#pragma GCC diagnostic ignored "-Wpsabi"
#endif
#include "cokoslam/raster/rasterize_fwd.hpp"

#include <omp.h>

#include <algorithm>
#include <vector>

#include "cokoslam/raster/composite_alpha.hpp"
#include "cokoslam/raster/lanes.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"

namespace coko::raster {

namespace {

// Per-thread scratch of the forward kernel: the current batch and every chunk's state.
template <typename S>
struct FwdScratch {
  TileBatch<S> batch;
  std::vector<S> state;          // [chunk][6][L]: T, r, g, b, depth, alpha
  std::vector<int32_t> state_i;  // [chunk][2][L]: last, done (mask)
  std::vector<uint8_t> chunk_done;
};

// One tile. Each chunk (a run of L pixels of a row) walks, front to back, the entries whose
// footprint meets it, with its state in registers, and stops once all its pixels are done. The
// tile is walked in batches (TileBatch); the chunks keep their state between batches, and the
// tile stops gathering when every chunk is done.
template <typename S, int L, bool Fused>
COKO_INLINE void fwd_tile(int64_t t, const BinsView& bins, const Splat<S>* splats, const CompositeParams& p,
                          FwdScratch<S>& scratch, S* out_rgb, S* out_depth, S* out_alpha, S* out_T, int32_t* out_last) {
  using LN = Lanes<S, L>;
  using V = typename LN::V;
  using I = typename LN::I;
  const TileRect rect(t, p);
  const int64_t start = bins.tile_offsets[t];
  const int count = int(bins.tile_offsets[t + 1] - start);
  const int chunks_x = (rect.w + L - 1) / L, n_chunks = rect.h * chunks_x;
  scratch.state.resize(size_t(n_chunks) * 6 * L);
  scratch.state_i.resize(size_t(n_chunks) * 2 * L);
  scratch.chunk_done.assign(n_chunks, 0);
  for (int ch = 0; ch < n_chunks; ++ch) {
    S* f = scratch.state.data() + size_t(ch) * 6 * L;
    int32_t* i = scratch.state_i.data() + size_t(ch) * 2 * L;
    LN::store(f, V{} + S(1));
    for (int q = 1; q < 6; ++q) LN::store(f + q * L, V{});
    LN::store(i, I{} - 1);
    const int n_px = std::min(L, rect.w - (ch % chunks_x) * L);
    LN::store(i + L, I{} + (LN::iota() >= n_px));  // lanes past the image edge start done
  }
  const AlphaRule<S> rule(p);
  TileBatch<S>& batch = scratch.batch;
  int alive = n_chunks;
  for (int b0 = 0; b0 < count && alive > 0; b0 += TileBatch<S>::kSize) {
    batch.template gather<L>(bins.tile_gauss + start, count, b0, splats, rect);
    for (int row = 0; row < rect.h; ++row) {
      const int v = rect.y0 + row;
      const int32_t* lo = batch.row_lo_of(row);
      const int32_t* hi = batch.row_hi_of(row);
      for (int cx = 0; cx < chunks_x; ++cx) {
        const int ch = row * chunks_x + cx;
        const int n = batch.list_size(row, cx);
        if (scratch.chunk_done[ch] || n == 0) continue;
        const int32_t* entries = batch.list(row, cx);
        S* f = scratch.state.data() + size_t(ch) * 6 * L;
        int32_t* fi = scratch.state_i.data() + size_t(ch) * 2 * L;
        V T = LN::load(f), cr = LN::load(f + L), cg = LN::load(f + 2 * L), cb = LN::load(f + 3 * L);
        V dep = LN::load(f + 4 * L), acc = LN::load(f + 5 * L);
        I last = LN::load(fi);
        auto done = LN::load(fi + L) != 0;  // as a mask
        const I u = LN::iota() + (rect.x0 + cx * L);
        const V px = LN::to_float(u);
        for (int j = 0; j < n; ++j) {
          const int kb = entries[j];
          const Splat<S>& e = batch.sp[kb];
          const V alpha = rule.template eval<L, Fused>(e.a, e.b, e.c, e.op, px - e.mx, S(v) - e.my).alpha;
          const auto use = (u >= lo[kb]) & (u <= hi[kb]) & mask_not(done) & rule.counts(alpha);
          const V t_next = rule.next_T(T, alpha);
          const auto stop = use & rule.stops(t_next);
          const auto add = use & mask_not(stop);
          const V w = select(add, alpha * T, V{});
          cr = mul_add<Fused>(w, V{} + e.cr, cr);
          cg = mul_add<Fused>(w, V{} + e.cg, cg);
          cb = mul_add<Fused>(w, V{} + e.cb, cb);
          dep = mul_add<Fused>(w, V{} + e.z, dep);
          acc += w;
          T = select(add, t_next, T);
          last = select(add, I{} + (b0 + kb), last);
          done = done | stop;
          if ((j & 7) == 7 && LN::all(done)) break;
        }
        if (LN::all(done)) scratch.chunk_done[ch] = 1, --alive;
        LN::store(f, T), LN::store(f + L, cr), LN::store(f + 2 * L, cg), LN::store(f + 3 * L, cb);
        LN::store(f + 4 * L, dep), LN::store(f + 5 * L, acc);
        LN::store(fi, last);
        LN::store(fi + L, I{} + done);
      }
    }
  }
  const S bg0 = S(p.background[0]), bg1 = S(p.background[1]), bg2 = S(p.background[2]);
  for (int ch = 0; ch < n_chunks; ++ch) {
    const S* f = scratch.state.data() + size_t(ch) * 6 * L;
    const int32_t* fi = scratch.state_i.data() + size_t(ch) * 2 * L;
    const int x_start = rect.x0 + (ch % chunks_x) * L;
    const int n_px = std::min(L, rect.x0 + rect.w - x_start);
    const int64_t pix0 = int64_t(rect.y0 + ch / chunks_x) * p.width + x_start;
    for (int l = 0; l < n_px; ++l) {
      const int64_t pix = pix0 + l;
      const S T = f[l];
      out_rgb[3 * pix] = f[L + l] + T * bg0;
      out_rgb[3 * pix + 1] = f[2 * L + l] + T * bg1;
      out_rgb[3 * pix + 2] = f[3 * L + l] + T * bg2;
      out_depth[pix] = f[4 * L + l];
      out_alpha[pix] = f[5 * L + l];
      out_T[pix] = T;
      out_last[pix] = fi[l];
    }
  }
}

COKO_TARGET_AVX2_FMA void fwd_tile_avx2(int64_t t, const BinsView& bins, const Splat<float>* splats,
                                         const CompositeParams& p, FwdScratch<float>& scratch, float* out_rgb,
                                         float* out_depth, float* out_alpha, float* out_T, int32_t* out_last) {
  fwd_tile<float, kLanes, true>(t, bins, splats, p, scratch, out_rgb, out_depth, out_alpha, out_T, out_last);
}

// Portable variant: SSE2 vectors of floats, or scalars for float64.
template <typename S>
void fwd_tile_generic(int64_t t, const BinsView& bins, const Splat<S>* splats, const CompositeParams& p,
                      FwdScratch<S>& scratch, S* out_rgb, S* out_depth, S* out_alpha, S* out_T, int32_t* out_last) {
  fwd_tile<S, sizeof(S) == 4 ? kPortableLanes : 1, false>(t, bins, splats, p, scratch, out_rgb, out_depth, out_alpha,
                                                          out_T, out_last);
}

}  // namespace

template <typename S>
void rasterize_forward(const S* means2d, const S* conics, const S* opacities, const S* colors, const S* depths,
                       const int32_t* radii, int64_t n, const BinsView& bins, const CompositeParams& p, S* out_rgb,
                       S* out_depth, S* out_alpha, S* out_T, int32_t* out_last, int num_threads) {
  std::vector<Splat<S>>& splats = reusable_buffer<Splat<S>, 0>();
  make_splats(means2d, conics, opacities, colors, depths, radii, n, p, num_threads, splats);
  auto tile_fn = &fwd_tile_generic<S>;
  if constexpr (sizeof(S) == 4) {
    if (use_avx2()) tile_fn = &fwd_tile_avx2;
  }
  const int64_t n_tiles = int64_t(tiles_x(p)) * tiles_y(p);
  // Tiles are independent and each writes only its own pixels: any schedule gives the same bits.
#pragma omp parallel num_threads(threads_for(bins.n_isect, 2048, num_threads))
  {
    thread_local FwdScratch<S> scratch;  // reused across calls (OpenMP threads persist)
#pragma omp for schedule(dynamic, 1)
    for (int64_t t = 0; t < n_tiles; ++t)
      tile_fn(t, bins, splats.data(), p, scratch, out_rgb, out_depth, out_alpha, out_T, out_last);
  }
}

template void rasterize_forward<float>(const float*, const float*, const float*, const float*, const float*,
                                       const int32_t*, int64_t, const BinsView&, const CompositeParams&, float*,
                                       float*, float*, float*, int32_t*, int);
template void rasterize_forward<double>(const double*, const double*, const double*, const double*, const double*,
                                        const int32_t*, int64_t, const BinsView&, const CompositeParams&, double*,
                                        double*, double*, double*, int32_t*, int);

}  // namespace coko::raster
