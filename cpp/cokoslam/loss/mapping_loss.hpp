// The mapper's per-view photometric + geometric loss and its gradient in one call (torch-free).
//
//   mask = depth_gt > 0, n = max(#mask, 1)
//   l1_color = sum_{mask} sum_c |rgb - rgb_gt| / (3 n)
//   l1_depth = sum_{mask} |depth - depth_gt| / n
//   color    = (1 - rho) l1_color + rho (1 - SSIM(rgb, rgb_gt))      (the SSIM term only when rho > 0)
//   loss     = lambda_c color + lambda_d l1_depth
//
// SSIM is cokoslam.evaluation.image.ssim: per channel, local moments under an 11x11 Gaussian window
// (sigma 1.5, the separable 1D taps normalised to sum 1) with zero padding ('same' output size),
// C1 = 0.01^2, C2 = 0.03^2, the SSIM map averaged over all H * W * 3 values (border pixels included).
// Gradients of |.| use sign() with sign(0) = 0, like torch's abs.
//
// Images are row-major: rgb [H, W, 3] (channels interleaved), depth [H, W]. Results do not depend on
// the thread count (every value is computed by the same operations in the same order; the sums are
// per-row partial sums added in row order).
#pragma once
#include <cstdint>

namespace coko::loss {

constexpr int kSsimWindow = 11;
constexpr double kSsimSigma = 1.5;
constexpr double kSsimC1 = 0.01 * 0.01;
constexpr double kSsimC2 = 0.03 * 0.03;

struct MappingLossWeights {
  double rho = 0.0;       // SSIM weight inside the colour term; the SSIM is skipped when rho <= 0
  double lambda_c = 1.0;  // colour term weight
  double lambda_d = 1.0;  // depth term weight
};

struct MappingLossValue {
  double loss;
  double l1_color;  // the masked colour L1 (before the weights)
  double ssim;      // mean SSIM; NaN when rho <= 0 (not computed)
  double l1_depth;  // the masked depth L1
  int64_t valid;    // pixels with depth_gt > 0
};

// The loss and, when grad_rgb and grad_depth are not null, d loss / d rgb [H, W, 3] and
// d loss / d depth [H, W] written to those caller-allocated arrays. height, width >= 1.
// num_threads <= 0: all OpenMP threads.
template <typename S>
MappingLossValue mapping_loss(const S* rgb, const S* depth, const S* rgb_gt, const S* depth_gt, int64_t height,
                              int64_t width, const MappingLossWeights& weights, S* grad_rgb, S* grad_depth,
                              int num_threads);

// The 1D window [kSsimWindow] as cokoslam.evaluation.image._gaussian_1d builds it (in double,
// then rounded to S).
template <typename S>
void ssim_window(S* taps);

}  // namespace coko::loss
