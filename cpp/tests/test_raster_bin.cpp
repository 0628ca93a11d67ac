// Tile binning (cokoslam/raster/bin.hpp): depth order, per-tile lists and gradient slots.
#include <gtest/gtest.h>

#include <vector>

#include "cokoslam/raster/bin.hpp"

using coko::raster::bin_tiles;
using coko::raster::CompositeParams;
using coko::raster::depth_order;
using coko::raster::TileBins;

TEST(RasterBin, DepthOrderBreaksTiesByIndexAndSkipsCulled) {
  const std::vector<float> depths = {3.0f, 1.0f, 2.0f, 1.0f, 0.5f, 2.0f, 1.0f};
  const std::vector<int32_t> radii = {1, 1, 1, 1, 0, 1, 1};
  const std::vector<int32_t> order = depth_order(depths.data(), radii.data(), int64_t(depths.size()));
  EXPECT_EQ(order, (std::vector<int32_t>{1, 3, 6, 2, 5, 0}));
  const std::vector<double> d64 = {2.0, 1.0 + 1e-15, 1.0, 2.0};
  const std::vector<int32_t> r64 = {1, 1, 1, 1};
  EXPECT_EQ(depth_order(d64.data(), r64.data(), 4), (std::vector<int32_t>{2, 1, 0, 3}));
}

TEST(RasterBin, TileListsAndSlots) {
  // Image 40x20 with 16 px tiles: 3x2 tiles. Three isotropic Gaussians (conic 1/var).
  const CompositeParams p{40, 20, 16, 1.0 / 255, 0.99, 1e-4, {0, 0, 0}};
  const double var = 4.0;
  const std::vector<float> means2d = {16.0f, 15.5f,   // on a tile corner: 4 tiles
                                      3.0f, 3.0f,     // inside tile 0
                                      30.0f, 10.0f};  // tiles 1, 2, 4, 5
  const std::vector<float> conics = {float(1 / var), 0, float(1 / var), float(1 / var), 0, float(1 / var),
                                     float(1 / var), 0, float(1 / var)};
  const std::vector<float> opacities = {0.9f, 0.9f, 0.9f};
  const std::vector<float> depths = {2.0f, 1.0f, 3.0f};
  const std::vector<int32_t> radii = {6, 6, 15};
  const TileBins bins =
      bin_tiles(means2d.data(), conics.data(), opacities.data(), depths.data(), radii.data(), 3, p, 2);
  ASSERT_EQ(bins.tile_offsets.size(), 7u);
  EXPECT_EQ(bins.gauss_offsets, (std::vector<int64_t>{0, 4, 5, 9}));
  auto tile = [&](int t) {
    return std::vector<int32_t>(bins.tile_gauss.begin() + bins.tile_offsets[t],
                                bins.tile_gauss.begin() + bins.tile_offsets[t + 1]);
  };
  EXPECT_EQ(tile(0), (std::vector<int32_t>{1, 0}));  // front to back
  EXPECT_EQ(tile(1), (std::vector<int32_t>{0, 2}));
  EXPECT_EQ(tile(2), (std::vector<int32_t>{2}));
  EXPECT_EQ(tile(3), (std::vector<int32_t>{0}));
  EXPECT_EQ(tile(4), (std::vector<int32_t>{0, 2}));
  EXPECT_EQ(tile(5), (std::vector<int32_t>{2}));
  // Every slot belongs to the Gaussian whose range holds it, and each slot is used once.
  std::vector<int> used(bins.tile_slot.size(), 0);
  for (size_t k = 0; k < bins.tile_slot.size(); ++k) {
    const int32_t g = bins.tile_gauss[k], s = bins.tile_slot[k];
    EXPECT_GE(s, bins.gauss_offsets[g]);
    EXPECT_LT(s, bins.gauss_offsets[g + 1]);
    ++used[s];
  }
  for (int u : used) EXPECT_EQ(u, 1);
}

TEST(RasterBin, GaussiansThatCannotReachAlphaMinGetNoTiles) {
  const CompositeParams p{32, 32, 16, 1.0 / 255, 0.99, 1e-4, {0, 0, 0}};
  const std::vector<float> means2d = {16, 16, 16, 16};
  const std::vector<float> conics = {0.25f, 0, 0.25f, 0.25f, 0, 0.25f};
  const std::vector<float> opacities = {0.002f, 0.5f};  // below 1/255, above
  const std::vector<float> depths = {1, 1};
  const std::vector<int32_t> radii = {6, 6};
  const TileBins bins =
      bin_tiles(means2d.data(), conics.data(), opacities.data(), depths.data(), radii.data(), 2, p, 1);
  EXPECT_EQ(bins.gauss_offsets, (std::vector<int64_t>{0, 0, 4}));
}
