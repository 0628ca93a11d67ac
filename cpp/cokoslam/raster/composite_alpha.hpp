// The per-pixel alpha of the compositing rule (docs/conventions.md, "Compositing"), written once
// for every kernel that composites: rasterize_fwd.cpp, rasterize_bwd.cpp and pose_gn.cpp.
//
//   sigma = 0.5 (a dx^2 + c dy^2) + b dx dy,   dx = u - mx, dy = v - my
//   alpha = min(alpha_max, o exp(-sigma));     skipped when alpha < alpha_min
//   T_next = T (1 - alpha);                    the pixel stops when T_next <= transmittance_min
//
// The backward pass recomputes the forward's alphas instead of storing them, so both must round
// every operation identically: they call these functions with the same arguments, in the same
// scalar type and lane width, and the AVX2 build has no FMA (simd_dispatch.hpp). The functions
// take L pixels (lanes.hpp): dx per lane, dy per lane or shared. L == 1 is the scalar
// version (float64 kernels, the Gauss-Newton pass, and tests replaying a kernel pixel by pixel;
// a float lane gives the same bits as the scalar float version, both round each step as IEEE).
#pragma once
#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/lanes.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"

// See lanes.hpp: 32-byte vectors returned by always-inlined functions draw ABI notes.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wpsabi"
#endif

namespace coko::raster {

// A Gaussian's alpha at L pixels, with the intermediate values the backward pass needs.
template <typename S, int L>
struct PixelAlpha {
  using V = typename Lanes<S, L>::V;
  V gauss;  // exp(-sigma)
  V og;     // o exp(-sigma), before the cap (the cap blocks the gradient where og > alpha_max)
  V alpha;  // min(alpha_max, og)
};

// The rule's thresholds in the kernel's scalar type S.
template <typename S>
struct AlphaRule {
  S alpha_min, alpha_max, t_min;

  explicit AlphaRule(const CompositeParams& p)
      : alpha_min(S(p.alpha_min)), alpha_max(S(p.alpha_max)), t_min(S(p.transmittance_min)) {}

  // Alpha of the Gaussian with conic (a, b, c) and opacity o at offsets (dx, dy) from its mean.
  // Fused: the same formula with fused multiply-adds (the AVX2 kernels; simd_dispatch.hpp).
  // dy is one value for all lanes (D = S) or one per lane (D = V, chunks of several rows); a lane
  // gets the same bits either way.
  template <int L, bool Fused = false, typename D>
  COKO_INLINE PixelAlpha<S, L> eval(S a, S b, S c, S opacity, typename Lanes<S, L>::V dx, D dy) const {
    using V = typename Lanes<S, L>::V;
    const D cdy2 = c * dy * dy;
    const V sigma = mul_add<Fused>(b * dx, V{} + dy, S(0.5) * mul_add<Fused>(a * dx, dx, V{} + cdy2));
    const V gauss = exp_neg_lanes<S, L, Fused>(-sigma);
    const V og = opacity * gauss;
    return {gauss, og, select(og < alpha_max, og, V{} + alpha_max)};
  }

  // Mask (bool for L == 1) of the lanes where the Gaussian is not skipped: alpha >= alpha_min.
  template <typename V>
  COKO_INLINE auto counts(V alpha) const {
    return alpha >= alpha_min;
  }

  // Transmittance behind a Gaussian of this alpha.
  template <typename V>
  COKO_INLINE V next_T(V T, V alpha) const {
    return T * (S(1) - alpha);
  }

  // Mask of the lanes that stop before this Gaussian (it is not counted, nor any later one).
  template <typename V>
  COKO_INLINE auto stops(V t_next) const {
    return t_next <= t_min;
  }
};

}  // namespace coko::raster

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif
