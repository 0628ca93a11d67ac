// The backward compositing kernel of one tile (rasterize_bwd.hpp describes the op), templated
// like fwd_tile.hpp, and the gradient-slot layout it writes. Internal to cpp/cokoslam/raster:
// rasterize_bwd.cpp instantiates the portable and AVX2 variants, composite_avx512.cpp the AVX-512
// one.
#pragma once
#include <algorithm>
#include <cstdint>
#include <vector>

#include "cokoslam/raster/composite_alpha.hpp"
#include "cokoslam/raster/composite_common.hpp"
#include "cokoslam/raster/lanes.hpp"

namespace coko::raster {

// Gradient slot layout: one entry per (tile, Gaussian) pair.
enum Slot { kMx, kMy, kCa, kCb, kCc, kOp, kR, kG, kB, kZ, kSlotSize };
// Slots are padded to 16 values (a cache line of floats): neighbouring tiles, often on different
// threads, write neighbouring slots of the same Gaussian.
constexpr int64_t kSlotStride = 16;

// Per-thread scratch of the backward kernel: the current batch, every chunk's state, and the
// per-lane gradient sums of the batch's entries.
template <typename S>
struct BwdScratch {
  TileBatch<S> batch;
  std::vector<S> state;          // [chunk][11][L]: T, R_r, R_g, R_b, R_depth, R_alpha, and the 5 output gradients
  std::vector<int32_t> last;     // [chunk][L]
  std::vector<int32_t> k_last;   // [chunk]: largest `last` of the chunk
  std::vector<S> acc;            // [batch entry][kSlotSize][L]
  std::vector<uint8_t> touched;  // [batch entry]
};
constexpr int kBwdState = 11;

// acc[0 .. L) += x y (unaligned: a std::vector gives no vector alignment).
template <typename S, int L, bool Fused>
COKO_INLINE void add_product(S* acc, typename Lanes<S, L>::V x, typename Lanes<S, L>::V y) {
  Lanes<S, L>::store(acc, mul_add<Fused>(x, y, Lanes<S, L>::load(acc)));
}

// One tile, chunk by chunk and batch by batch (see fwd_tile), back to front: each chunk walks
// its overlapping entries from the last one counted at any of its pixels. Gradient sums go to
// per-entry, per-lane accumulators, reduced into the entries' slots after each batch in a fixed
// order. With `rec` (the forward's record of this tile) the batches are replayed from it, bit for
// bit what gathering would give, and `splats` is not read; a batch it lacks sets *missing and
// ends the tile (the caller then runs again without records).
template <typename S, int L, int W, bool GEOM, bool Fused>
COKO_INLINE void bwd_tile(int64_t t, const BinsView& bins, const Splat<S>* splats, const CompositeParams& p,
                          BwdScratch<S>& scratch, const S* final_T, const int32_t* last_in, const S* v_rgb,
                          const S* v_depth, const S* v_alpha, S* slots, const TileRecord* rec, uint8_t* missing) {
  using LN = Lanes<S, L>;
  using V = typename LN::V;
  using I = typename LN::I;
  constexpr int H = ChunkShape<L, W>::kH;
  const ChunkLanes<S, L, W> lanes;
  const TileChunks<W, H> tile(t, bins, p);
  const TileRect& rect = tile.rect;
  const int n_chunks = tile.n_chunks;
  scratch.state.resize(size_t(n_chunks) * kBwdState * L);
  scratch.last.resize(size_t(n_chunks) * L);
  scratch.k_last.resize(n_chunks);
  const S bg[3] = {S(p.background[0]), S(p.background[1]), S(p.background[2])};
  int tile_last = -1;
  for (int ch = 0; ch < n_chunks; ++ch) {  // initial state: T_final, R = background (rgb) or 0
    const int x_start = tile.x_of(ch), y_start = tile.y_of(ch);  // in the tile
    S* f = scratch.state.data() + size_t(ch) * kBwdState * L;
    int32_t* last = scratch.last.data() + size_t(ch) * L;
    int k_last = -1;
    for (int l = 0; l < L; ++l) {
      const int x = x_start + l % W, y = y_start + l / W;
      const bool in = x < rect.w && y < rect.h;
      const int64_t pix = in ? int64_t(rect.y0 + y) * p.width + rect.x0 + x : 0;
      f[l] = in ? final_T[pix] : S(1);
      for (int c = 0; c < 3; ++c) f[(1 + c) * L + l] = bg[c];
      f[4 * L + l] = f[5 * L + l] = S(0);
      for (int c = 0; c < 3; ++c) f[(6 + c) * L + l] = in ? v_rgb[3 * pix + c] : S(0);
      f[9 * L + l] = in ? v_depth[pix] : S(0);
      f[10 * L + l] = in ? v_alpha[pix] : S(0);
      last[l] = in ? last_in[pix] : -1;
      k_last = std::max(k_last, last[l]);
    }
    scratch.k_last[ch] = k_last;
    tile_last = std::max(tile_last, k_last);
  }
  const AlphaRule<S> rule(p);
  constexpr int kBatch = TileBatch<S>::kSize;
  TileBatch<S>& batch = scratch.batch;
  for (int b0 = tile_last < 0 ? -1 : tile_last / kBatch * kBatch; b0 >= 0; b0 -= kBatch) {
    if (!rec) {
      batch.template gather<W, H, kSpanRows<L>>(bins.tile_gauss + tile.start, tile.count, b0, splats, rect);
    } else if (!batch.load(*rec, tile.count, b0, rect, W, H)) {
      *missing = 1;
      return;
    }
    const size_t acc_size = size_t(batch.size) * kSlotSize * L;
    if (scratch.acc.size() < acc_size) scratch.acc.resize(acc_size);
    std::fill_n(scratch.acc.begin(), acc_size, S(0));
    scratch.touched.assign(batch.size, 0);
    for (int ch = 0; ch < n_chunks; ++ch) {
      const uint32_t* entries = batch.list(ch);
      int j = batch.list_size(ch) - 1;
      // after every pixel's last one
      while (j >= 0 && b0 + TileBatch<S>::entry_of(entries[j]) > scratch.k_last[ch]) --j;
      if (j < 0) continue;
      S* f = scratch.state.data() + size_t(ch) * kBwdState * L;
      V T = LN::load(f);
      // Normalised remainders R_f of rgb, depth, alpha behind the current entry (see the header).
      V Rr = LN::load(f + L), Rg = LN::load(f + 2 * L), Rb = LN::load(f + 3 * L);
      V Rd = LN::load(f + 4 * L), Ra = LN::load(f + 5 * L);
      const V gr = LN::load(f + 6 * L), gg = LN::load(f + 7 * L), gb = LN::load(f + 8 * L);
      const V gd = LN::load(f + 9 * L), ga = LN::load(f + 10 * L);
      const I last = LN::load(scratch.last.data() + size_t(ch) * L);
      const V px = LN::to_float(lanes.col + (rect.x0 + tile.x_of(ch)));
      const V py = LN::to_float(lanes.row + (rect.y0 + tile.y_of(ch)));
      for (; j >= 0; --j) {
        const int kb = TileBatch<S>::entry_of(entries[j]);
        const Splat<S>& e = batch.sp[kb];
        // The same call as in fwd_tile: the alphas (and every skip decision) match bit for bit.
        const V dx = px - e.mx, dy = py - e.my;
        const PixelAlpha<S, L> pa = rule.template eval<L, Fused>(e.a, e.b, e.c, e.op, dx, dy);
        const V gauss = pa.gauss, og = pa.og, alpha = pa.alpha;
        const auto covered = (lanes.bit & int32_t(TileBatch<S>::lanes_of(entries[j]))) != 0;
        const auto use = covered & (last >= b0 + kb) & rule.counts(alpha);
        // Lanes that do not use this entry get alpha 0: every update below is then exactly a
        // no-op for them (x * 1, 0 * c + 1 * R).
        const V au = select(use, alpha, V{});
        const V one_minus = S(1) - au;
        // T_k from T_{k+1}. The reciprocal does not depend on T, so only a multiply stays on the
        // loop-carried chain (a division there would bound the loop by its latency).
        const V tk = T * (S(1) / one_minus);
        const V w = au * tk;
        V dot = mul_add<Fused>(gg, e.cg - Rg, gr * (e.cr - Rr));
        dot = mul_add<Fused>(gb, e.cb - Rb, dot);
        dot = mul_add<Fused>(gd, e.z - Rd, dot);
        const V v_a = tk * mul_add<Fused>(ga, S(1) - Ra, dot);
        T = tk;
        Rr = mul_add<Fused>(au, V{} + e.cr, one_minus * Rr);
        Rg = mul_add<Fused>(au, V{} + e.cg, one_minus * Rg);
        Rb = mul_add<Fused>(au, V{} + e.cb, one_minus * Rb);
        Rd = mul_add<Fused>(au, V{} + e.z, one_minus * Rd);
        Ra = mul_add<Fused>(one_minus, Ra, au);
        // alpha = o exp(-sigma) below the cap; the cap blocks the gradient (as torch.clamp does).
        const V v_a_live = select(use & (og <= rule.alpha_max), v_a, V{});
        S* acc = scratch.acc.data() + size_t(kb) * kSlotSize * L;
        add_product<S, L, Fused>(acc + kR * L, w, gr);
        add_product<S, L, Fused>(acc + kG * L, w, gg);
        add_product<S, L, Fused>(acc + kB * L, w, gb);
        add_product<S, L, Fused>(acc + kZ * L, w, gd);
        add_product<S, L, Fused>(acc + kOp * L, v_a_live, gauss);
        if constexpr (GEOM) {
          const V v_sigma = -v_a_live * og;
          add_product<S, L, Fused>(acc + kCa * L, v_sigma, S(0.5) * dx * dx);
          add_product<S, L, Fused>(acc + kCb * L, v_sigma, dx * dy);
          add_product<S, L, Fused>(acc + kCc * L, v_sigma, S(0.5) * dy * dy);
          add_product<S, L, Fused>(acc + kMx * L, -v_sigma, mul_add<Fused>(V{} + e.b, dy, e.a * dx));
          add_product<S, L, Fused>(acc + kMy * L, -v_sigma, mul_add<Fused>(V{} + e.c, dy, e.b * dx));
        }
        scratch.touched[kb] = 1;
      }
      LN::store(f, T);
      LN::store(f + L, Rr), LN::store(f + 2 * L, Rg), LN::store(f + 3 * L, Rb);
      LN::store(f + 4 * L, Rd), LN::store(f + 5 * L, Ra);
    }
    // Per-lane sums -> the batch entries' slots, lanes in a fixed order.
    for (int kb = 0; kb < batch.size; ++kb) {
      if (!scratch.touched[kb]) continue;  // its slot stays 0
      const S* acc = scratch.acc.data() + size_t(kb) * kSlotSize * L;
      S* slot = slots + int64_t(bins.tile_slot[tile.start + b0 + kb]) * kSlotStride;
      for (int q = 0; q < kSlotSize; ++q) {
        S sum = S(0);
        for (int l = 0; l < L; ++l) sum += acc[q * L + l];
        slot[q] = sum;
      }
    }
  }
}

}  // namespace coko::raster
