// A batch of L adjacent pixels processed together by the compositing kernels.
// For L > 1 the lanes are GCC/Clang vector types: one source compiles to SSE2 in the portable
// build and to AVX2 in the AVX2 build (simd_dispatch.hpp), with no intrinsics. L == 1 is plain
// scalars, used for float64 where speed does not matter.
#pragma once
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>

#include "cokoslam/raster/simd_dispatch.hpp"

// Functions returning 32-byte vectors draw an ABI note in the portable build; they are all
// inlined and never cross an ABI boundary.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wpsabi"
#endif

namespace coko::raster {

// Vector types by width (GCC does not apply vector_size to a typedef that depends on a template
// parameter, hence one specialisation per width).
template <int L>
struct FloatVec;
template <>
struct FloatVec<4> {
  typedef float V __attribute__((vector_size(16)));
  typedef int32_t I __attribute__((vector_size(16)));
};
template <>
struct FloatVec<8> {
  typedef float V __attribute__((vector_size(32)));
  typedef int32_t I __attribute__((vector_size(32)));
};
template <>
struct FloatVec<16> {
  typedef float V __attribute__((vector_size(64)));
  typedef int32_t I __attribute__((vector_size(64)));
};

template <typename S, int L>
struct Lanes {
  static_assert(sizeof(S) == 4, "vector lanes are float32; float64 uses L == 1");
  using V = typename FloatVec<L>::V;  // values
  using I = typename FloatVec<L>::I;  // ints and comparison masks (-1 / 0)
  static V load(const S* p) {
    V v;
    std::memcpy(&v, p, sizeof(V));
    return v;
  }
  static I load(const int32_t* p) {
    I v;
    std::memcpy(&v, p, sizeof(I));
    return v;
  }
  static void store(S* p, V v) { std::memcpy(p, &v, sizeof(V)); }
  static void store(int32_t* p, I v) { std::memcpy(p, &v, sizeof(I)); }
  static I iota() {
    I v;
    for (int l = 0; l < L; ++l) v[l] = l;
    return v;
  }
  static V to_float(I x) { return __builtin_convertvector(x, V); }
  static I to_int(V x) { return __builtin_convertvector(x, I); }  // truncates
  static V bits_to_float(I x) {
    V v;
    std::memcpy(&v, &x, sizeof(V));
    return v;
  }
  static bool all(I mask) {
    bool r = true;
    for (int l = 0; l < L; ++l) r = r && mask[l] != 0;
    return r;
  }
};

template <typename S>
struct Lanes<S, 1> {
  using V = S;
  using I = int32_t;
  static V load(const S* p) { return *p; }
  static I load(const int32_t* p) { return *p; }
  static void store(S* p, V v) { *p = v; }
  static void store(int32_t* p, I v) { *p = v; }
  static I iota() { return 0; }
  static V to_float(I x) { return V(x); }
  static I to_int(V x) { return I(x); }
  static V bits_to_float(I x) {
    float f;
    std::memcpy(&f, &x, sizeof(f));
    return V(f);
  }
  static bool all(bool mask) { return mask; }
};

// Lane-wise select that works for scalars (bool mask) and vectors (-1/0 integer mask).
template <typename M, typename T>
inline T select(M mask, T a, T b) {
  return mask ? a : b;
}

// Lane-wise sqrt of non-negative values (callers compile with no-math-errno, so each lane is
// one instruction and GCC merges them into a vector sqrt).
template <typename S, int L>
inline typename Lanes<S, L>::V sqrt_lanes(typename Lanes<S, L>::V x) {
  if constexpr (L == 1) {
    return std::sqrt(x);
  } else {
    for (int l = 0; l < L; ++l) x[l] = std::sqrt(x[l]);
    return x;
  }
}

// Lane-wise logical not of a mask: vector masks are -1/0 integers, scalar masks are bool/int.
template <typename M>
inline M mask_not(M mask) {
  if constexpr (std::is_arithmetic_v<M>) {
    return !mask;
  } else {
    return ~mask;
  }
}

// a * b + c lane-wise. Fused: one rounding (std::fma per lane, which GCC turns into one vector
// fused multiply-add where the caller's target has FMA; the scalar version is what tests replay
// the fused kernels with). Not fused: a multiply then an add, two roundings.
template <bool Fused, typename V>
COKO_INLINE V mul_add(V a, V b, V c) {
  if constexpr (!Fused) {
    return a * b + c;
  } else if constexpr (std::is_arithmetic_v<V>) {
    return std::fma(a, b, c);
  } else {
    constexpr int L = int(sizeof(V) / sizeof(a[0]));
    V r;
    for (int l = 0; l < L; ++l) r[l] = std::fma(a[l], b[l], c[l]);
    return r;
  }
}

// exp(x) for x <= 0, lane-wise: Cody-Waite range reduction and a degree-6 polynomial (Cephes
// coefficients), about 1-2 ulp in float, with fused multiply-adds when Fused. No branches, so it
// vectorises. float64 uses std::exp.
template <typename S, int L, bool Fused = false>
COKO_INLINE typename Lanes<S, L>::V exp_neg_lanes(typename Lanes<S, L>::V x) {
  using LN = Lanes<S, L>;
  using V = typename LN::V;
  if constexpr (std::is_same_v<S, double>) {
    return std::exp(x);
  } else {
    x = select(x < S(-87), V{} + S(-87), x);  // below this the result is < 1e-37 anyway
    const V t = x * S(1.44269504088896341);
    // Round to nearest with the 1.5 * 2^23 trick (SSE2 has no vector round instruction).
    const V n = (t + S(12582912.0)) - S(12582912.0);
    const V k = V{} + S(1);  // V{} + s broadcasts s (a no-op for scalars)
    const V r = mul_add<Fused>(n, k * S(2.12194440e-4), mul_add<Fused>(n, k * S(-0.693359375), x));
    V p = mul_add<Fused>(r, k * S(1.9875691500e-4), k * S(1.3981999507e-3));
    p = mul_add<Fused>(p, r, k * S(8.3334519073e-3));
    p = mul_add<Fused>(p, r, k * S(4.1665795894e-2));
    p = mul_add<Fused>(p, r, k * S(1.6666665459e-1));
    p = mul_add<Fused>(p, r, k * S(5.0000001201e-1));
    p = mul_add<Fused>(p * r, r, r) + S(1);
    return p * LN::bits_to_float((LN::to_int(n) + 127) << 23);
  }
}

}  // namespace coko::raster

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif
