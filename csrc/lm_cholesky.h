// Both C++ solvers' small dense solve (refine_kernels.cpp's 6x6 pose step, ba_minimizer.cpp's
// reduced camera systems up to 64 unknowns): LAPACK's calls and views cost more than the
// arithmetic at these sizes.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

namespace imgeom {

// The Cholesky factor L (n x n row-major, lower triangle written) of symmetric positive definite
// S (its lower triangle read), in T (Banachiewicz); false where S is not positive definite (a
// pivot <= 0 or nan).
template <typename T>
bool cholesky_factor(const T* S, int64_t n, T* L) {
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j <= i; ++j) {
      T sum = S[i * n + j];
      for (int64_t k = 0; k < j; ++k) sum -= L[i * n + k] * L[j * n + k];
      if (i == j) {
        if (!(sum > T(0))) return false;
        L[i * n + i] = std::sqrt(sum);
      } else {
        L[i * n + j] = sum / L[j * n + j];
      }
    }
  return true;
}

// y = (L L^T)^-1 b, by L z = b and L^T y = z.
template <typename T>
void cholesky_substitute(const T* L, const T* b, int64_t n, T* y) {
  for (int64_t i = 0; i < n; ++i) {
    T sum = b[i];
    for (int64_t k = 0; k < i; ++k) sum -= L[i * n + k] * y[k];
    y[i] = sum / L[i * n + i];
  }
  for (int64_t i = n - 1; i >= 0; --i) {
    T sum = y[i];
    for (int64_t k = i + 1; k < n; ++k) sum -= L[k * n + i] * y[k];
    y[i] = sum / L[i * n + i];
  }
}

// y = S^-1 b for symmetric positive definite S (n x n row-major, its lower triangle read) by
// Cholesky in T; false where S is not positive definite. N > 0 fixes n at compile time (the
// factor on the stack, the loops unrolled), N = 0 takes n.
template <int N, typename T>
bool cholesky_solve(const T* S, const T* b, int64_t n_runtime, T* y) {
  const int64_t n = N > 0 ? N : n_runtime;
  std::array<T, (N > 0 ? N * N : 1)> on_stack{};
  std::vector<T> on_heap(N > 0 ? 0 : n * n, T(0));
  T* L = N > 0 ? on_stack.data() : on_heap.data();
  if (!cholesky_factor(S, n, L)) return false;
  cholesky_substitute(L, b, n, y);
  return true;
}

// S^-1 (n x n row-major) of symmetric positive definite S, column by column from one factor;
// false where S is not positive definite. `work`: n^2 + 2 n entries.
template <typename T>
bool cholesky_inverse(const T* S, int64_t n, T* inverse, T* work) {
  T *L = work, *e = work + n * n, *column = work + n * n + n;
  std::fill(L, L + n * n, T(0));
  if (!cholesky_factor(S, n, L)) return false;
  for (int64_t j = 0; j < n; ++j) {
    std::fill(e, e + n, T(0));
    e[j] = T(1);
    cholesky_substitute(L, e, n, column);
    for (int64_t i = 0; i < n; ++i) inverse[i * n + j] = column[i];
  }
  return true;
}

}  // namespace imgeom
