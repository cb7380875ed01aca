// Both C++ solvers' small dense solve (refine_kernels.cpp's 6x6 pose step, ba_minimizer.cpp's
// reduced camera systems up to 64 unknowns): LAPACK's calls and views cost more than the
// arithmetic at these sizes.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

namespace imgeom {

// y = S^-1 b for symmetric positive definite S (n x n row-major, its lower triangle read) by
// Cholesky (Banachiewicz) in T; false where S is not positive definite (a pivot <= 0 or nan).
// N > 0 fixes n at compile time (the factor on the stack, the loops unrolled), N = 0 takes n.
template <int N, typename T>
bool cholesky_solve(const T* S, const T* b, int64_t n_runtime, T* y) {
  const int64_t n = N > 0 ? N : n_runtime;
  std::array<T, (N > 0 ? N * N : 1)> on_stack{};
  std::vector<T> on_heap(N > 0 ? 0 : n * n, T(0));
  T* L = N > 0 ? on_stack.data() : on_heap.data();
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
  for (int64_t i = 0; i < n; ++i) {  // L z = b
    T sum = b[i];
    for (int64_t k = 0; k < i; ++k) sum -= L[i * n + k] * y[k];
    y[i] = sum / L[i * n + i];
  }
  for (int64_t i = n - 1; i >= 0; --i) {  // L^T y = z
    T sum = y[i];
    for (int64_t k = i + 1; k < n; ++k) sum -= L[k * n + i] * y[k];
    y[i] = sum / L[i * n + i];
  }
  return true;
}

}  // namespace imgeom
