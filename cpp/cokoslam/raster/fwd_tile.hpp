// The forward compositing kernel of one tile (rasterize_fwd.hpp describes the op), templated on
// the scalar type, the lanes per chunk and whether multiply-adds fuse. Internal to
// cpp/cokoslam/raster: rasterize_fwd.cpp instantiates the portable and AVX2 variants,
// composite_avx512.cpp the AVX-512 one (under its own target, see there).
#pragma once
#include <algorithm>
#include <cstdint>
#include <vector>

#include "cokoslam/raster/composite_alpha.hpp"
#include "cokoslam/raster/composite_common.hpp"
#include "cokoslam/raster/lanes.hpp"

namespace coko::raster {

// Per-thread scratch of the forward kernel: the current batch and every chunk's state.
template <typename S>
struct FwdScratch {
  TileBatch<S> batch;
  std::vector<S> state;          // [chunk][6][L]: T, r, g, b, depth, alpha
  std::vector<int32_t> state_i;  // [chunk][2][L]: last, done (mask)
  std::vector<uint8_t> chunk_done;
};

// One tile. Each chunk (a block of W x L/W pixels, ChunkShape) walks, front to back, the entries
// whose footprint meets it, with its state in registers, and stops once all its pixels are done.
// The tile is walked in batches (TileBatch); the chunks keep their state between batches, and the
// tile stops gathering when every chunk is done. With `rec`, every gathered batch is also saved
// there for the backward (TileRecord).
template <typename S, int L, int W, bool Fused>
COKO_INLINE void fwd_tile(int64_t t, const BinsView& bins, const Splat<S>* splats, const CompositeParams& p,
                          FwdScratch<S>& scratch, S* out_rgb, S* out_depth, S* out_alpha, S* out_T, int32_t* out_last,
                          TileRecord* rec) {
  using LN = Lanes<S, L>;
  using V = typename LN::V;
  using I = typename LN::I;
  constexpr int H = ChunkShape<L, W>::kH;
  const ChunkLanes<S, L, W> lanes;
  const TileChunks<W, H> tile(t, bins, p);
  const TileRect& rect = tile.rect;
  const int n_chunks = tile.n_chunks;
  scratch.state.resize(size_t(n_chunks) * 6 * L);
  scratch.state_i.resize(size_t(n_chunks) * 2 * L);
  scratch.chunk_done.assign(n_chunks, 0);
  for (int ch = 0; ch < n_chunks; ++ch) {
    S* f = scratch.state.data() + size_t(ch) * 6 * L;
    int32_t* i = scratch.state_i.data() + size_t(ch) * 2 * L;
    LN::store(f, V{} + S(1));
    for (int q = 1; q < 6; ++q) LN::store(f + q * L, V{});
    LN::store(i, I{} - 1);
    // Lanes past the image's (or tile's) right or bottom edge start done.
    const I outside = (lanes.col >= rect.w - tile.x_of(ch)) | (lanes.row >= rect.h - tile.y_of(ch));
    LN::store(i + L, I{} + outside);
  }
  const AlphaRule<S> rule(p);
  TileBatch<S>& batch = scratch.batch;
  int alive = n_chunks;
  if (rec) rec->clear(), rec->splats.reserve(size_t(tile.count) * sizeof(Splat<S>));
  for (int b0 = 0; b0 < tile.count && alive > 0; b0 += TileBatch<S>::kSize) {
    batch.template gather<W, H, kSpanRows<L>>(bins.tile_gauss + tile.start, tile.count, b0, splats, rect);
    if (rec) batch.save(*rec);
    for (int ch = 0; ch < n_chunks; ++ch) {
      const int n = batch.list_size(ch);
      if (scratch.chunk_done[ch] || n == 0) continue;
      const uint32_t* entries = batch.list(ch);
      S* f = scratch.state.data() + size_t(ch) * 6 * L;
      int32_t* fi = scratch.state_i.data() + size_t(ch) * 2 * L;
      V T = LN::load(f), cr = LN::load(f + L), cg = LN::load(f + 2 * L), cb = LN::load(f + 3 * L);
      V dep = LN::load(f + 4 * L), acc = LN::load(f + 5 * L);
      I last = LN::load(fi);
      auto done = LN::load(fi + L) != 0;  // as a mask
      const V px = LN::to_float(lanes.col + (rect.x0 + tile.x_of(ch)));
      const V py = LN::to_float(lanes.row + (rect.y0 + tile.y_of(ch)));
      for (int j = 0; j < n; ++j) {
        const int kb = TileBatch<S>::entry_of(entries[j]);
        const Splat<S>& e = batch.sp[kb];
        const V alpha = rule.template eval<L, Fused>(e.a, e.b, e.c, e.op, px - e.mx, py - e.my).alpha;
        const auto covered = (lanes.bit & int32_t(TileBatch<S>::lanes_of(entries[j]))) != 0;
        const auto use = covered & mask_not(done) & rule.counts(alpha);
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
  const S bg0 = S(p.background[0]), bg1 = S(p.background[1]), bg2 = S(p.background[2]);
  for (int ch = 0; ch < n_chunks; ++ch) {
    const S* f = scratch.state.data() + size_t(ch) * 6 * L;
    const int32_t* fi = scratch.state_i.data() + size_t(ch) * 2 * L;
    const int x_start = tile.x_of(ch), y_start = tile.y_of(ch);  // in the tile
    for (int l = 0; l < L; ++l) {
      const int x = x_start + l % W, y = y_start + l / W;
      if (x >= rect.w || y >= rect.h) continue;
      const int64_t pix = int64_t(rect.y0 + y) * p.width + rect.x0 + x;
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

}  // namespace coko::raster
