// SLEEF's AVX2 kernels, exported by libtorch_cpu (the functions torch.sin and torch.cos run on
// the CPU), used a block of elements at a time: sin/cos for the Rodrigues coefficients
// (imgeom_loops.h). Weak symbols, so that a torch without them still loads this library and the
// scalar libm loops run.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>
#define IMGEOM_SLEEF 1
extern "C" {
__m256 Sleef_sinf8_u10(__m256) __attribute__((weak));
__m256 Sleef_cosf8_u10(__m256) __attribute__((weak));
__m256d Sleef_sind4_u10(__m256d) __attribute__((weak));
__m256d Sleef_cosd4_u10(__m256d) __attribute__((weak));
}
#endif

namespace imgeom {

// Whether the AVX2 copies of the kernels may run: the CPU has AVX2 and FMA, and the process
// was not started with TORCH_IMGEOM_NO_AVX2=1 (which runs the generic copies, for tests and
// for comparing). Read once.
inline bool avx2_enabled() {
#if defined(__x86_64__) && defined(__GNUC__)
  static const bool ok = [] {
    const char* off = std::getenv("TORCH_IMGEOM_NO_AVX2");
    return !(off && std::strcmp(off, "1") == 0) && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  }();
  return ok;
#else
  return false;
#endif
}

constexpr int64_t kTrigBlock = 64;  // a multiple of the vector widths (8 floats, 4 doubles)

#ifdef IMGEOM_SLEEF
inline bool vector_trig_available() {
  static const bool ok = avx2_enabled() && Sleef_sinf8_u10 != nullptr && Sleef_cosf8_u10 != nullptr &&
                         Sleef_sind4_u10 != nullptr && Sleef_cosd4_u10 != nullptr;
  return ok;
}
__attribute__((target("avx2,fma"))) inline void trig_block_avx2(const float* x, const float* h, float* sx,
                                                                 float* cx, float* sh, bool cos_too) {
  for (int64_t k = 0; k < kTrigBlock; k += 8) {
    const __m256 vx = _mm256_loadu_ps(x + k);
    _mm256_storeu_ps(sx + k, Sleef_sinf8_u10(vx));
    if (cos_too) _mm256_storeu_ps(cx + k, Sleef_cosf8_u10(vx));
    _mm256_storeu_ps(sh + k, Sleef_sinf8_u10(_mm256_loadu_ps(h + k)));
  }
}
__attribute__((target("avx2,fma"))) inline void trig_block_avx2(const double* x, const double* h, double* sx,
                                                                 double* cx, double* sh, bool cos_too) {
  for (int64_t k = 0; k < kTrigBlock; k += 4) {
    const __m256d vx = _mm256_loadu_pd(x + k);
    _mm256_storeu_pd(sx + k, Sleef_sind4_u10(vx));
    if (cos_too) _mm256_storeu_pd(cx + k, Sleef_cosd4_u10(vx));
    _mm256_storeu_pd(sh + k, Sleef_sind4_u10(_mm256_loadu_pd(h + k)));
  }
}
#endif

// sx = sin(x), cx = cos(x) (when cos_too), sh = sin(h) over kTrigBlock entries.
template <typename T>
inline void trig_block(const T* x, const T* h, T* sx, T* cx, T* sh, bool cos_too) {
#ifdef IMGEOM_SLEEF
  if (vector_trig_available()) return trig_block_avx2(x, h, sx, cx, sh, cos_too);
#endif
  for (int64_t k = 0; k < kTrigBlock; ++k) {
    sx[k] = std::sin(x[k]);
    if (cos_too) cx[k] = std::cos(x[k]);
    sh[k] = std::sin(h[k]);
  }
}

}  // namespace imgeom
