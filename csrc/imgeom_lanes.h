// The per-element math of imgeom_math.h is written once for T a scalar (float, double) or a
// GCC vector of them ("lanes": W elements side by side, one per lane). This header holds the
// few words that differ between the two:
//
//   lit<T>(c)          the constant c in T (static_cast, or c in every lane)
//   cond ? a : b       a vector mask selects lane by lane (GCC evaluates both sides then)
//   lane_sqrt/sin/...  std:: for scalars; SLEEF (torch's own) or per-lane libm for vectors
//
// Vector types by copy: the generic kernels use 16-byte vectors (SSE2 / NEON registers), the
// AVX2 copies 32-byte ones. Distinct types, so each overload below belongs to one copy, and
// the 32-byte overloads are compiled for AVX2 (SLEEF's 8 x float / 4 x double kernels).
#pragma once

#include <cmath>
#include <cstdint>
#include <type_traits>
#include <utility>
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>  // the non-temporal stores of imgeom_lane_loops.h's stream_store
#endif

#include "imgeom_sleef.h"

namespace imgeom {

// Orders the non-temporal stores of imgeom_lane_loops.h's stream_store before what follows (they
// are weakly ordered): before a chunk's results are handed to another thread.
inline void stream_fence() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_sfence();
#endif
}

typedef float F4 __attribute__((vector_size(16)));
typedef double D2 __attribute__((vector_size(16)));
#ifdef IMGEOM_SLEEF
typedef float F8 __attribute__((vector_size(32)));
typedef double D4 __attribute__((vector_size(32)));
#endif

// The scalar type of T: T itself, or the element type of a vector.
template <typename T, typename = void>
struct ScalarOfT {
  using type = T;
};
template <typename T>
struct ScalarOfT<T, std::void_t<decltype(std::declval<T>()[0])>> {
  using type = std::decay_t<decltype(std::declval<T>()[0])>;
};
template <typename T>
using ScalarOf = typename ScalarOfT<T>::type;
template <typename T>
constexpr int kLanesOf = static_cast<int>(sizeof(T) / sizeof(ScalarOf<T>));

template <typename T>
inline T lit(double c) {
  if constexpr (std::is_same_v<T, ScalarOf<T>>) {
    return static_cast<T>(c);
  } else {
    return T{} + static_cast<ScalarOf<T>>(c);
  }
}

// f lane by lane (for the functions without a vector kernel on this copy).
template <typename T, typename F>
inline T per_lane(T x, const F& f) {
  if constexpr (std::is_same_v<T, ScalarOf<T>>) {
    return f(x);
  } else {
    for (int l = 0; l < kLanesOf<T>; ++l) x[l] = f(x[l]);
    return x;
  }
}
template <typename T, typename F>
inline T per_lane(T y, T x, const F& f) {
  if constexpr (std::is_same_v<T, ScalarOf<T>>) {
    return f(y, x);
  } else {
    for (int l = 0; l < kLanesOf<T>; ++l) y[l] = f(y[l], x[l]);
    return y;
  }
}

// std::fn lane by lane (sqrt and abs compile to vector instructions, -fno-math-errno); the
// AVX2 copy's overloads below take SLEEF's kernels instead where torch exports them.
#define IMGEOM_LANE_LIBM(name, fn)                                      \
  template <typename T>                                                 \
  inline T name(T x) {                                                  \
    return per_lane(x, [](ScalarOf<T> v) { return std::fn(v); });      \
  }
IMGEOM_LANE_LIBM(lane_sqrt, sqrt)
IMGEOM_LANE_LIBM(lane_sin, sin)
IMGEOM_LANE_LIBM(lane_cos, cos)
IMGEOM_LANE_LIBM(lane_atan, atan)
IMGEOM_LANE_LIBM(lane_abs, abs)
#undef IMGEOM_LANE_LIBM
template <typename T>
inline T lane_atan2(T y, T x) {
  return per_lane(y, x, [](ScalarOf<T> a, ScalarOf<T> b) { return std::atan2(a, b); });
}
// std::max(a, b) lane by lane: a unless a < b (a when b is nan).
template <typename T>
inline T lane_max(T a, T b) {
  return a < b ? b : a;
}

#ifdef IMGEOM_SLEEF
extern "C" {
__m256 Sleef_atanf8_u10(__m256) __attribute__((weak));
__m256d Sleef_atand4_u10(__m256d) __attribute__((weak));
__m256 Sleef_atan2f8_u10(__m256, __m256) __attribute__((weak));
__m256d Sleef_atan2d4_u10(__m256d, __m256d) __attribute__((weak));
}
#define IMGEOM_AVX2_FN __attribute__((target("avx2,fma"))) inline
IMGEOM_AVX2_FN F8 lane_sqrt(F8 x) { return (F8)_mm256_sqrt_ps((__m256)x); }
IMGEOM_AVX2_FN D4 lane_sqrt(D4 x) { return (D4)_mm256_sqrt_pd((__m256d)x); }
// SLEEF's kernel where it is there, else the libm template above (lane_sin<F8> names it).
IMGEOM_AVX2_FN F8 lane_sin(F8 x) {
  return vector_trig_available() ? (F8)Sleef_sinf8_u10((__m256)x) : lane_sin<F8>(x);
}
IMGEOM_AVX2_FN D4 lane_sin(D4 x) {
  return vector_trig_available() ? (D4)Sleef_sind4_u10((__m256d)x) : lane_sin<D4>(x);
}
IMGEOM_AVX2_FN F8 lane_cos(F8 x) {
  return vector_trig_available() ? (F8)Sleef_cosf8_u10((__m256)x) : lane_cos<F8>(x);
}
IMGEOM_AVX2_FN D4 lane_cos(D4 x) {
  return vector_trig_available() ? (D4)Sleef_cosd4_u10((__m256d)x) : lane_cos<D4>(x);
}
IMGEOM_AVX2_FN F8 lane_atan(F8 x) { return Sleef_atanf8_u10 ? (F8)Sleef_atanf8_u10((__m256)x) : lane_atan<F8>(x); }
IMGEOM_AVX2_FN D4 lane_atan(D4 x) { return Sleef_atand4_u10 ? (D4)Sleef_atand4_u10((__m256d)x) : lane_atan<D4>(x); }
IMGEOM_AVX2_FN F8 lane_atan2(F8 y, F8 x) {
  return Sleef_atan2f8_u10 ? (F8)Sleef_atan2f8_u10((__m256)y, (__m256)x) : lane_atan2<F8>(y, x);
}
IMGEOM_AVX2_FN D4 lane_atan2(D4 y, D4 x) {
  return Sleef_atan2d4_u10 ? (D4)Sleef_atan2d4_u10((__m256d)y, (__m256d)x) : lane_atan2<D4>(y, x);
}
#undef IMGEOM_AVX2_FN
#endif

}  // namespace imgeom
