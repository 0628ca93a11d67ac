// no-math-errno: lets sqrt compile to one instruction; no computed value changes (errno is never read).
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("no-math-errno")
#endif
#include "cokoslam/raster/bin.hpp"

#include <omp.h>

#include <algorithm>
#include <array>
#include <cstring>
#include <type_traits>

#include "cokoslam/raster/threads.hpp"
#include "cokoslam/raster/tile_math.hpp"

namespace coko::raster {

namespace {

// Stable LSD radix sort of `idx` by the bit patterns of positive floating-point keys (for
// positive IEEE numbers the bit pattern orders like the value). Input indices are ascending,
// so ties stay ordered by index. 8-bit digits; digits shared by all keys are skipped.
template <typename scalar_t>
void radix_sort_by_key(std::vector<int32_t>& idx, const scalar_t* keys_in) {
  using key_t = std::conditional_t<sizeof(scalar_t) == 4, uint32_t, uint64_t>;
  const size_t m = idx.size();
  std::vector<key_t> keys(m), keys_tmp(m);
  std::vector<int32_t> idx_tmp(m);
  for (size_t i = 0; i < m; ++i) std::memcpy(&keys[i], &keys_in[idx[i]], sizeof(key_t));
  for (int shift = 0; shift < int(8 * sizeof(key_t)); shift += 8) {
    std::array<size_t, 257> count{};
    for (size_t i = 0; i < m; ++i) ++count[((keys[i] >> shift) & 0xff) + 1];
    bool single = false;
    for (int d = 1; d <= 256; ++d) single = single || count[d] == m;
    if (single) continue;
    for (int d = 0; d < 256; ++d) count[d + 1] += count[d];
    for (size_t i = 0; i < m; ++i) {
      const size_t dst = count[(keys[i] >> shift) & 0xff]++;
      keys_tmp[dst] = keys[i];
      idx_tmp[dst] = idx[i];
    }
    keys.swap(keys_tmp);
    idx.swap(idx_tmp);
  }
}

// Visits the tiles that the footprint of Gaussian g reaches, in row-major tile order.
template <typename scalar_t, typename Visit>
void for_each_tile(const Footprint<scalar_t>& fp, const CompositeParams& p, int n_tx, Visit&& visit) {
  const int ts = p.tile_size;
  for (int ty = fp.r0 / ts; ty <= fp.r1 / ts; ++ty) {
    int lo, hi;
    if (!footprint_band_columns(fp, ty * ts, ty * ts + ts - 1, p.width, lo, hi)) continue;
    for (int tx = lo / ts; tx <= hi / ts; ++tx) visit(ty * n_tx + tx);
  }
}

}  // namespace

template <typename scalar_t>
std::vector<int32_t> depth_order(const scalar_t* depths, const int32_t* radii, int64_t n) {
  std::vector<int32_t> order;
  order.reserve(n);
  for (int64_t i = 0; i < n; ++i)
    if (radii[i] > 0) order.push_back(int32_t(i));
  radix_sort_by_key(order, depths);  // visible depths are >= near > 0
  return order;
}

template <typename scalar_t>
TileBins bin_tiles(const scalar_t* means2d, const scalar_t* conics, const scalar_t* opacities,
                   const scalar_t* depths, const int32_t* radii, int64_t n, const CompositeParams& p,
                   int num_threads) {
  num_threads = threads_for(n, 4096, num_threads);
  const int n_tx = tiles_x(p), n_ty = tiles_y(p);
  const int64_t n_tiles = int64_t(n_tx) * n_ty;
  TileBins bins;
  bins.gauss_offsets.assign(n + 1, 0);

  // 1. Tiles of every Gaussian, Gaussian-major. Contiguous ranges of Gaussians go to their own
  // buffers (dynamically, for balance: culled Gaussians cluster), which are then concatenated
  // in range order, so the layout does not depend on the thread count.
  const int n_chunks = int(std::clamp<int64_t>(n / 1024, 1, 64));
  // Kept across calls (fresh buffers would page-fault, and page faults serialise the threads).
  // Bound to references here: inside the parallel region a thread_local name would resolve to
  // each worker's own instance.
  thread_local std::vector<std::vector<int32_t>> chunk_tiles_buffer;
  thread_local std::vector<int32_t> slot_tile_buffer;
  std::vector<std::vector<int32_t>>& chunk_tiles = chunk_tiles_buffer;
  std::vector<int32_t>& slot_tile = slot_tile_buffer;
  chunk_tiles.resize(std::max<size_t>(chunk_tiles.size(), n_chunks));
#pragma omp parallel for num_threads(num_threads) schedule(dynamic, 1)
  for (int ch = 0; ch < n_chunks; ++ch) {
    const int64_t g_begin = n * ch / n_chunks, g_end = n * (ch + 1) / n_chunks;
    // A local vector (swapped in and out to keep its capacity): pushing into chunk_tiles[ch]
    // directly would write vector headers that share cache lines with other threads'.
    std::vector<int32_t> tiles;
    tiles.swap(chunk_tiles[ch]);
    tiles.clear();
    for (int64_t g = g_begin; g < g_end; ++g) {
      Footprint<scalar_t> fp;
      const size_t before = tiles.size();
      if (make_footprint(means2d + 2 * g, conics + 3 * g, opacities[g], radii[g], p.alpha_min, p.width, p.height, fp))
        for_each_tile(fp, p, n_tx, [&](int64_t t) { tiles.push_back(int32_t(t)); });
      bins.gauss_offsets[g + 1] = int64_t(tiles.size() - before);
    }
    chunk_tiles[ch].swap(tiles);
  }
  for (int64_t g = 0; g < n; ++g) bins.gauss_offsets[g + 1] += bins.gauss_offsets[g];
  const int64_t n_isect = bins.gauss_offsets[n];
  slot_tile.clear();
  for (int ch = 0; ch < n_chunks; ++ch)
    slot_tile.insert(slot_tile.end(), chunk_tiles[ch].begin(), chunk_tiles[ch].end());

  // 3. Counting sort of the slots by tile, visiting Gaussians front to back. Each thread takes a
  // contiguous range of the depth order; a thread's entries of a tile go after those of the
  // ranges before it, so every tile's list stays in depth order for any thread count.
  const std::vector<int32_t> order = depth_order(depths, radii, n);
  const int n_ranges = std::max(1, threads_for(n_isect, 16384, num_threads));
  std::vector<int64_t> counts(size_t(n_ranges) * n_tiles, 0);  // [range][tile]
  auto range_of = [&](int r) {
    return std::make_pair(int64_t(order.size()) * r / n_ranges, int64_t(order.size()) * (r + 1) / n_ranges);
  };
#pragma omp parallel for num_threads(n_ranges) schedule(static, 1)
  for (int r = 0; r < n_ranges; ++r) {
    const auto [i0, i1] = range_of(r);
    int64_t* count = counts.data() + size_t(r) * n_tiles;
    for (int64_t i = i0; i < i1; ++i) {
      const int32_t g = order[i];
      for (int64_t s = bins.gauss_offsets[g]; s < bins.gauss_offsets[g + 1]; ++s) ++count[slot_tile[s]];
    }
  }
  bins.tile_offsets.assign(n_tiles + 1, 0);
  int64_t total = 0;
  for (int64_t t = 0; t < n_tiles; ++t) {  // counts become each range's first position in the tile
    bins.tile_offsets[t] = total;
    for (int r = 0; r < n_ranges; ++r) {
      const int64_t c = counts[size_t(r) * n_tiles + t];
      counts[size_t(r) * n_tiles + t] = total;
      total += c;
    }
  }
  bins.tile_offsets[n_tiles] = total;
  bins.tile_gauss.resize(n_isect);
  bins.tile_slot.resize(n_isect);
#pragma omp parallel for num_threads(n_ranges) schedule(static, 1)
  for (int r = 0; r < n_ranges; ++r) {
    const auto [i0, i1] = range_of(r);
    int64_t* cursor = counts.data() + size_t(r) * n_tiles;
    for (int64_t i = i0; i < i1; ++i) {
      const int32_t g = order[i];
      for (int64_t s = bins.gauss_offsets[g]; s < bins.gauss_offsets[g + 1]; ++s) {
        const int64_t dst = cursor[slot_tile[s]]++;
        bins.tile_gauss[dst] = g;
        bins.tile_slot[dst] = int32_t(s);
      }
    }
  }
  return bins;
}

template TileBins bin_tiles<float>(const float*, const float*, const float*, const float*, const int32_t*, int64_t,
                                   const CompositeParams&, int);
template TileBins bin_tiles<double>(const double*, const double*, const double*, const double*, const int32_t*,
                                    int64_t, const CompositeParams&, int);
template std::vector<int32_t> depth_order<float>(const float*, const int32_t*, int64_t);
template std::vector<int32_t> depth_order<double>(const double*, const int32_t*, int64_t);

}  // namespace coko::raster
