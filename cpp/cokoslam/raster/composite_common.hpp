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

// Columns [lo[j], hi[j]] (inclusive, empty when lo > hi) that the kernels visit in row
// v0 + j * row_step, j < n_rows, clipped to [x_min, x_max]: the square's columns intersected with
// the row's chord of the sigma <= cut ellipse. Forward and backward both call this, so they visit
// the same pixels (and a row gets the same span in any lane, for any row_step). Computes L rows at
// a time; lo and hi need room for n_rows rounded up to a multiple of L. F is a Footprint<S> or a
// Splat<S>.
template <typename S, int L, typename F>
COKO_INLINE void footprint_row_spans(const F& fp, int v0, int n_rows, int x_min, int x_max,
                                           int32_t* __restrict lo, int32_t* __restrict hi, int row_step = 1) {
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
    const V dy = LN::to_float(LN::iota() * row_step + (v0 + j0 * row_step)) - fp.my;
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

// A chunk: the L pixels a kernel composites together, a block of W columns by L / W rows of a
// tile. Lane l is the pixel (l % W, l / W) of the block. Square-ish blocks waste fewer lanes than
// a run of one row: a footprint a few pixels across meets fewer 4x4 blocks than 16x1 runs, and
// each block it meets has more of its pixels inside.
template <int L, int W>
struct ChunkShape {
  static_assert(L % W == 0, "a chunk is W columns by L / W rows");
  static constexpr int kW = W, kH = L / W;
};

// Per-lane constants of a chunk shape: each lane's column and row in the block, and its bit.
template <typename S, int L, int W>
struct ChunkLanes {
  using I = typename Lanes<S, L>::I;
  I col, row, bit;
  ChunkLanes() {
    const I l = Lanes<S, L>::iota();
    for (int k = 0; k < L; ++k) col[k] = l[k] % W, row[k] = l[k] / W, bit[k] = int32_t(1u << k);
  }
};
template <typename S, int W>
struct ChunkLanes<S, 1, W> {
  int32_t col = 0, row = 0, bit = 1;
};

// A tile's entries and its grid of W x H chunks (row-major), as both compositing kernels walk them.
template <int W, int H>
struct TileChunks {
  TileRect rect;
  int64_t start;  // the tile's first entry in BinsView::tile_gauss
  int count;      // its entries
  int chunks_x, n_chunks;
  TileChunks(int64_t t, const BinsView& bins, const CompositeParams& p)
      : rect(t, p), start(bins.tile_offsets[t]), count(int(bins.tile_offsets[t + 1] - start)),
        chunks_x((rect.w + W - 1) / W), n_chunks(chunks_x * ((rect.h + H - 1) / H)) {}
  int x_of(int ch) const { return (ch % chunks_x) * W; }  // the chunk's first column, in the tile
  int y_of(int ch) const { return (ch / chunks_x) * H; }  // its first row, in the tile
};

// Rows whose footprint spans are computed together by a kernel of L lanes: at most 8, since a
// Gaussian's footprint meets about 7 rows of a tile on average (with groups of 16 the gather took
// 1.7x the compositing time of the AVX-512 forward instead of 1.5x, in a scratch timing).
template <int L>
constexpr int kSpanRows = L > 8 ? 8 : L;

// The compositing kernel variant that rasterize_forward and rasterize_backward run for scalar type
// S at the current SIMD level: a record is replayed only by the variant that made it.
template <typename S>
int composite_variant() {
  return sizeof(S) == 4 ? int(simd_level()) : 100;
}

// What the forward kernel gathered for one tile, batch by batch, for the backward to replay
// instead of gathering again (gathering was about a third of the backward's time): the batches'
// splats in list order, and each batch's chunk lists, concatenated.
struct TileRecord {
  std::vector<unsigned char> splats;  // Splat<S> of the gathered entries, [batches * kSize] at most
  std::vector<uint32_t> items;        // the chunk lists of batch 0, then batch 1, ...
  std::vector<int32_t> list_len;      // [batch * n_chunks + chunk]
  std::vector<int64_t> batch_items;   // [batch]: where the batch's lists start in items
  void clear() { splats.clear(), items.clear(), list_len.clear(), batch_items.clear(); }
  int batches() const { return int(batch_items.size()); }
};

// A forward call's records, one per tile, and the kernel variant that made them: a backward
// replays them only with the same variant (same lanes, chunk shape and scalar type) and tiles.
struct CompositeRecord {
  int variant = -1;  // -1: empty
  int64_t n_tiles = 0, n_isect = 0;
  std::vector<TileRecord> tiles;
};

// One batch of a tile's entries [first, first + size) (in list order, so front to back): their
// splats and, for each chunk, the batch entries whose visited pixels (footprint_row_spans) meet
// it, ascending, each with the chunk's lanes it covers. Kernels walk a tile batch by batch, so a
// deep tile whose pixels saturate early never gathers its far entries. Indices inside a batch
// are relative to `first`. Owned per thread; the vectors only grow.
template <typename S>
struct TileBatch {
  static constexpr int kSize = 256;    // entries per batch (list items keep the index in 8 bits)
  static constexpr int kPrefetch = 8;  // splats are read in depth order, i.e. at random
  int first = 0, size = 0;
  int chunks_x = 0, chunks_y = 0;  // chunks per tile row and column
  std::vector<Splat<S>> sp;        // [size]
  // [chunk * kSize + i]: (lanes << 8) | entry, lanes a bit mask (bit l: lane l of the chunk)
  std::vector<uint32_t> lists;
  std::vector<int32_t> list_len;   // [chunk]
  std::vector<int> row_lo, row_hi;
  std::vector<uint32_t> row_bits;  // [tile row]: the current entry's columns in a window
  static constexpr int kWindow = 32;

  // Chunks of W x H pixels; footprint spans are computed RowGroup rows at a time (lanes.hpp).
  template <int W, int H, int RowGroup>
  COKO_INLINE void gather(const int32_t* tile_ids, int tile_count, int batch_first, const Splat<S>* splats,
                          const TileRect& rect) {
    static_assert(W * H <= 24, "the lane mask must fit next to the 8-bit entry index");
    static_assert(kWindow % W == 0, "chunks must not straddle a column window");
    first = batch_first;
    size = std::min(kSize, tile_count - first);
    chunks_x = (rect.w + W - 1) / W;
    chunks_y = (rect.h + H - 1) / H;
    const size_t n_lists = size_t(chunks_x) * chunks_y;
    if (sp.size() < size_t(kSize)) sp.resize(kSize);
    if (lists.size() < size_t(kSize) * n_lists) lists.resize(size_t(kSize) * n_lists);
    list_len.assign(n_lists, 0);
    if (row_lo.size() < size_t(rect.h + RowGroup)) row_lo.resize(rect.h + RowGroup), row_hi.resize(rect.h + RowGroup);
    if (row_bits.size() < size_t(rect.h + H)) row_bits.resize(rect.h + H);
    const int x1 = rect.x0 + rect.w - 1, y1 = rect.y0 + rect.h - 1;
    const int32_t* ids = tile_ids + first;
    for (int j = 0; j < size; ++j) {
      if (first + j + kPrefetch < tile_count) __builtin_prefetch(splats + ids[j + kPrefetch]);
      const Splat<S>& s = sp[j] = splats[ids[j]];
      const int v0 = std::max(int(s.r0), rect.y0), v1 = std::min(int(s.r1), y1);
      if (v0 > v1) continue;
      footprint_row_spans<S, RowGroup>(s, v0, v1 - v0 + 1, rect.x0, x1, row_lo.data(), row_hi.data());
      // Column bit masks of the rows, 32 columns (a window) at a time: bit c of row_bits[r] is
      // column window_x + c of tile row r. Branch-free; rows outside [v0, v1] stay 0.
      const int r0 = v0 - rect.y0, r1 = v1 - rect.y0;
      const int cy0 = r0 / H, cy1 = r1 / H;
      for (int window_x = rect.x0; window_x <= x1; window_x += kWindow) {
        std::fill(row_bits.begin() + cy0 * H, row_bits.begin() + (cy1 + 1) * H, 0u);
        uint32_t any = 0;
        for (int r = r0; r <= r1; ++r) {
          const int l = std::max(row_lo[r - r0], window_x), h = std::min(row_hi[r - r0], window_x + kWindow - 1);
          // (2 << (h - l)) - 1: h - l + 1 ones (for 32 the shift wraps to 0 and the result to ~0).
          const uint32_t bits = l <= h ? ((2u << (h - l)) - 1u) << (l - window_x) : 0u;
          row_bits[r] = bits;
          any |= bits;
        }
        if (any == 0) continue;
        const int cx_first = (window_x - rect.x0) / W;
        const int cx_lo = cx_first + __builtin_ctz(any) / W, cx_hi = cx_first + (31 - __builtin_clz(any)) / W;
        for (int cy = cy0; cy <= cy1; ++cy) {
          const uint32_t* rows = row_bits.data() + cy * H;
          for (int cx = cx_lo; cx <= cx_hi; ++cx) {
            const int shift = (cx - cx_first) * W;
            uint32_t lanes = 0;
            for (int q = 0; q < H; ++q) lanes |= ((rows[q] >> shift) & ((1u << W) - 1u)) << (q * W);
            const size_t list = size_t(cy) * chunks_x + cx;
            lists[list * kSize + list_len[list]] = (lanes << 8) | uint32_t(j);  // branch-free append
            list_len[list] += int(lanes != 0);
          }
        }
      }
    }
  }

  // Appends this batch (the one just gathered) to the tile's record.
  void save(TileRecord& rec) const {
    const size_t n_lists = size_t(chunks_x) * chunks_y;
    const unsigned char* bytes = reinterpret_cast<const unsigned char*>(sp.data());
    rec.splats.insert(rec.splats.end(), bytes, bytes + size_t(size) * sizeof(Splat<S>));
    rec.batch_items.push_back(int64_t(rec.items.size()));
    for (size_t ch = 0; ch < n_lists; ++ch) {
      rec.list_len.push_back(list_len[ch]);
      rec.items.insert(rec.items.end(), lists.begin() + ch * kSize, lists.begin() + ch * kSize + list_len[ch]);
    }
  }

  // Restores the batch starting at entry batch_first from a record `save` wrote for this tile,
  // exactly as `gather` would make it. False when the record does not hold that batch.
  bool load(const TileRecord& rec, int tile_count, int batch_first, const TileRect& rect, int W, int H) {
    const int b = batch_first / kSize;
    if (batch_first % kSize != 0 || b >= rec.batches()) return false;
    first = batch_first;
    size = std::min(kSize, tile_count - first);
    chunks_x = (rect.w + W - 1) / W;
    chunks_y = (rect.h + H - 1) / H;
    const size_t n_lists = size_t(chunks_x) * chunks_y;
    const size_t bytes = size_t(size) * sizeof(Splat<S>);
    if ((size_t(b) + 1) * n_lists > rec.list_len.size() || size_t(first) * sizeof(Splat<S>) + bytes > rec.splats.size())
      return false;
    if (sp.size() < size_t(kSize)) sp.resize(kSize);
    if (lists.size() < size_t(kSize) * n_lists) lists.resize(size_t(kSize) * n_lists);
    std::memcpy(sp.data(), rec.splats.data() + size_t(first) * sizeof(Splat<S>), bytes);
    list_len.assign(rec.list_len.begin() + b * n_lists, rec.list_len.begin() + (b + 1) * n_lists);
    const uint32_t* item = rec.items.data() + rec.batch_items[b];
    for (size_t ch = 0; ch < n_lists; ++ch) {
      std::memcpy(lists.data() + ch * kSize, item, size_t(list_len[ch]) * sizeof(uint32_t));
      item += list_len[ch];
    }
    return true;
  }

  const uint32_t* list(int chunk) const { return lists.data() + size_t(chunk) * kSize; }
  int list_size(int chunk) const { return list_len[chunk]; }
  static int entry_of(uint32_t item) { return int(item & 0xff); }
  static uint32_t lanes_of(uint32_t item) { return item >> 8; }
};

}  // namespace coko::raster
