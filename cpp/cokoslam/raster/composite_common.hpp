// Pieces shared by the forward and backward compositing kernels (internal to cpp/cokoslam/raster);
// the per-pixel alpha itself is in composite_alpha.hpp.
#pragma once
#include <omp.h>

#include <cstdint>
#include <cstring>
#include <vector>

#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/lanes.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"
#include "cokoslam/raster/threads.hpp"
#include "cokoslam/raster/tile_math.hpp"

namespace coko::raster {

// Read-only view of TileBins (the Python side keeps the arrays between forward and backward).
struct BinsView {
  const int64_t* tile_offsets;   // [n_tiles + 1]
  const int32_t* tile_gauss;     // [n_isect]
  const int32_t* tile_slot;      // [n_isect]
  const int64_t* gauss_offsets;  // [N + 1]
  int64_t n_isect;
};

// Everything the compositing kernels read about one Gaussian, packed in one cache line: the
// footprint (tile_math.hpp) plus opacity, colour and depth.
template <typename S>
struct alignas(64) Splat {
  S mx, my;       // mean2d
  S a, b, c;      // conic
  S det_c, cut;   // a c - b^2, sigma_cut
  S op, cr, cg, cb, z;
  int16_t c0, c1, r0, r1;  // footprint columns and rows, inclusive; empty when r0 > r1
  bool bounded;
};

// Splats of all Gaussians into `splats`, computed once per call; forward and backward compute
// the very same values, so they visit exactly the same pixels.
template <typename S>
void make_splats(const S* means2d, const S* conics, const S* opacities, const S* colors, const S* depths,
                 const int32_t* radii, int64_t n, const CompositeParams& p, int num_threads,
                 std::vector<Splat<S>>& splats) {
  splats.resize(n);
#pragma omp parallel for num_threads(threads_for(n, 8192, num_threads)) schedule(static)
  for (int64_t g = 0; g < n; ++g) {
    Footprint<S> fp{};
    Splat<S>& sp = splats[g];
    if (!make_footprint(means2d + 2 * g, conics + 3 * g, opacities[g], radii[g], p.alpha_min, p.width, p.height,
                        fp))
      fp.r0 = 1, fp.r1 = 0;  // empty
    sp.mx = fp.mx; sp.my = fp.my; sp.a = fp.a; sp.b = fp.b; sp.c = fp.c;
    sp.det_c = fp.det_c; sp.cut = fp.cut; sp.bounded = fp.bounded;
    sp.c0 = int16_t(fp.c0); sp.c1 = int16_t(fp.c1); sp.r0 = int16_t(fp.r0); sp.r1 = int16_t(fp.r1);
    sp.op = opacities[g];
    sp.cr = colors[3 * g]; sp.cg = colors[3 * g + 1]; sp.cb = colors[3 * g + 2];
    sp.z = depths[g];
  }
}

// Columns [lo[j], hi[j]] (inclusive, empty when lo > hi) that the kernels visit in row v0 + j,
// j < n_rows, clipped to [x_min, x_max]: the square's columns intersected with the row's chord
// of the sigma <= cut ellipse. Forward and backward both call this, so they visit the same pixels.
// Computes L rows at a time; lo and hi need room for n_rows rounded up to a multiple of L.
// F is a Footprint<S> or a Splat<S>.
template <typename S, int L, typename F>
COKO_INLINE void footprint_row_spans(const F& fp, int v0, int n_rows, int x_min, int x_max,
                                           int32_t* __restrict lo, int32_t* __restrict hi) {
  using LN = Lanes<S, L>;
  using V = typename LN::V;
  using I = typename LN::I;
  const int c_lo = std::max(int(fp.c0), x_min), c_hi = std::min(int(fp.c1), x_max);
  if (!fp.bounded) {
    for (int j = 0; j < n_rows; ++j) lo[j] = c_lo, hi[j] = c_hi;
    return;
  }
  const S two_a_cut = S(2) * fp.a * fp.cut;
  const S f_min = S(x_min - 1), f_max = S(x_max + 1);
  for (int j0 = 0; j0 < n_rows; j0 += L) {  // lo / hi have room for a whole last group of L
    const V dy = LN::to_float(LN::iota() + (v0 + j0)) - fp.my;
    const V disc = two_a_cut - fp.det_c * dy * dy;
    const V root = sqrt_lanes<S, L>(select(disc > S(0), disc, V{}));
    V flo = fp.mx + (-fp.b * dy - root) / fp.a;
    V fhi = fp.mx + (-fp.b * dy + root) / fp.a;
    flo = select(flo < f_min, V{} + f_min, select(flo > f_max, V{} + f_max, flo));
    fhi = select(fhi < f_min, V{} + f_min, select(fhi > f_max, V{} + f_max, fhi));
    // ceil / floor of values clipped to a small range (see floor_to_int).
    const I ti = LN::to_int(flo), hi_t = LN::to_int(fhi);
    I l = select(LN::to_float(ti) < flo, ti + 1, ti);
    I h = select(LN::to_float(hi_t) > fhi, hi_t - 1, hi_t);
    l = select(l < c_lo, I{} + c_lo, l);
    h = select(h > c_hi, I{} + c_hi, h);
    h = select(disc >= S(0), h, l - 1);
    if constexpr (L == 1) {
      lo[j0] = l, hi[j0] = h;
    } else {
      std::memcpy(lo + j0, &l, sizeof(l));
      std::memcpy(hi + j0, &h, sizeof(h));
    }
  }
}

// A buffer kept per calling thread and per purpose, so repeated calls reuse its memory instead
// of page-faulting fresh allocations (a few MB at most; held until the thread exits).
template <typename T, int Purpose>
std::vector<T>& reusable_buffer() {
  thread_local std::vector<T> buffer;
  return buffer;
}

// Pixel rectangle of one tile, clipped to the image.
struct TileRect {
  int x0, y0;  // first pixel
  int w, h;    // size (the last row/column of tiles may be smaller)
  TileRect(int64_t t, const CompositeParams& p) {
    const int n_tx = tiles_x(p);
    x0 = int(t % n_tx) * p.tile_size;
    y0 = int(t / n_tx) * p.tile_size;
    w = std::min(p.tile_size, p.width - x0);
    h = std::min(p.tile_size, p.height - y0);
  }
};

// One batch of a tile's entries [first, first + size) (in list order, so front to back): their
// splats, the columns each covers in every tile row, and for each chunk (a run of `chunk` pixels
// of a row) the batch entries that overlap it, ascending. Kernels walk a tile batch by batch, so
// a deep tile whose pixels saturate early never gathers its far entries. Indices inside a batch
// are relative to `first`. Owned per thread; the vectors only grow.
template <typename S>
struct TileBatch {
  static constexpr int kSize = 256;    // entries per batch
  static constexpr int kPrefetch = 8;  // splats are read in depth order, i.e. at random
  int first = 0, size = 0;
  int chunks_x = 0;                // chunks per row
  std::vector<Splat<S>> sp;        // [size]
  std::vector<int32_t> lo, hi;     // [row * kSize + j]: columns of entry j in that row (set where listed)
  std::vector<int32_t> lists;      // [(row * chunks_x + cx) * kSize + i]: entries overlapping a chunk
  std::vector<int32_t> list_len;   // [row * chunks_x + cx]
  std::vector<int> row_lo, row_hi;

  template <int chunk>
  COKO_INLINE void gather(const int32_t* tile_ids, int tile_count, int batch_first, const Splat<S>* splats,
                          const TileRect& rect) {
    first = batch_first;
    size = std::min(kSize, tile_count - first);
    chunks_x = (rect.w + chunk - 1) / chunk;
    const size_t n_lists = size_t(rect.h) * chunks_x;
    if (sp.size() < size_t(kSize)) sp.resize(kSize);
    if (lo.size() < size_t(kSize) * rect.h) lo.resize(size_t(kSize) * rect.h), hi.resize(size_t(kSize) * rect.h);
    if (lists.size() < size_t(kSize) * n_lists) lists.resize(size_t(kSize) * n_lists);
    list_len.assign(n_lists, 0);
    if (row_lo.size() < size_t(rect.h + chunk)) row_lo.resize(rect.h + chunk), row_hi.resize(rect.h + chunk);
    const int x1 = rect.x0 + rect.w - 1, y1 = rect.y0 + rect.h - 1;
    const int32_t* ids = tile_ids + first;
    for (int j = 0; j < size; ++j) {
      if (first + j + kPrefetch < tile_count) __builtin_prefetch(splats + ids[j + kPrefetch]);
      const Splat<S>& s = sp[j] = splats[ids[j]];
      const int v0 = std::max(int(s.r0), rect.y0), v1 = std::min(int(s.r1), y1);
      if (v0 > v1) continue;
      footprint_row_spans<S, chunk>(s, v0, v1 - v0 + 1, rect.x0, x1, row_lo.data(), row_hi.data());
      for (int v = v0; v <= v1; ++v) {
        const int r = v - rect.y0, l = row_lo[v - v0], h = row_hi[v - v0];
        lo[size_t(r) * kSize + j] = l;
        hi[size_t(r) * kSize + j] = h;
        // Branch-free appends to the lists of the chunks that [l, h] meets.
        for (int cx = 0; cx < chunks_x; ++cx) {
          const int x_start = rect.x0 + cx * chunk;
          const size_t list = size_t(r) * chunks_x + cx;
          lists[list * kSize + list_len[list]] = j;
          list_len[list] += int((l <= h) & (l < x_start + chunk) & (h >= x_start));
        }
      }
    }
  }

  const int32_t* list(int row, int cx) const { return lists.data() + (size_t(row) * chunks_x + cx) * kSize; }
  int list_size(int row, int cx) const { return list_len[size_t(row) * chunks_x + cx]; }
  const int32_t* row_lo_of(int row) const { return lo.data() + size_t(row) * kSize; }
  const int32_t* row_hi_of(int row) const { return hi.data() + size_t(row) * kSize; }
};

}  // namespace coko::raster
