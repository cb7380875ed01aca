// Per-element math of every torch_imgeom op, templated on the scalar type, and each op's
// declaration for the kernel templates of imgeom_ops.h (the structs at the end).
//
// This header is the C++ twin of the torch-path formulas in torch_imgeom/{scalar,
// homogeneous,projection,affine,norm,rotation}.py: the same expressions in the same
// order, so both paths agree to rounding. Nothing here allocates or knows about tensors.
//
// Series thresholds, term counts and coefficients come from imgeom_series.h, generated from
// torch_imgeom/_series.py (the one table): Taylor in theta^2 below theta = 1, 9 terms for
// double, 6 for float; atan(sqrt t)/sqrt t below t = 1e-4 with 5 terms.
#pragma once

#include <array>
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

#include "imgeom_lanes.h"
#include "imgeom_series.h"

namespace imgeom {

// --- series (imgeom_series.h) ----------------------------------------------------------

constexpr double kPi = 3.141592653589793;
template <typename T>
constexpr int kTerms = series::Terms<ScalarOf<T>>::value;

// Horner in s from the last coefficient, each coefficient rounded to T first (as torch
// does with a Python float operand).
template <typename T, int Terms>
inline T horner(T s, const double* c) {
  T out = lit<T>(c[Terms - 1]);
  for (int j = Terms - 2; j >= 0; --j) out = out * s + lit<T>(c[j]);
  return out;
}

// Each function of s = x^2 below is its series below kBelowSq and its closed form above, chosen
// with ?: so that it reads the same for lanes (both sides computed, chosen lane by lane).

// cos(x) as a function of s = x^2.
template <typename T>
inline T cos_sq_arg(T s) {
  return s < lit<T>(series::kBelowSq) ? horner<T, kTerms<T>>(s, series::kCosSqArg) : lane_cos(lane_sqrt(s));
}

// sin(x)/x as a function of s = x^2; x is the angle where the caller has it.
template <typename T>
inline T sinc_sq_arg(T s, T x) {
  return s < lit<T>(series::kBelowSq) ? horner<T, kTerms<T>>(s, series::kSincSqArg) : lane_sin(x) / x;
}
template <typename T>
inline T sinc_sq_arg(T s) {
  return s < lit<T>(series::kBelowSq) ? horner<T, kTerms<T>>(s, series::kSincSqArg)
                                      : lane_sin(lane_sqrt(s)) / lane_sqrt(s);
}

// sinc'(x)/x = (x cos x - sin x)/x^3; -1/3 at 0.
template <typename T>
inline T sinc_deriv_over_x(T s, T x) {
  return s < lit<T>(series::kBelowSq) ? horner<T, kTerms<T>>(s, series::kSincDerivOverX)
                                      : (lane_cos(x) - lane_sin(x) / x) / (x * x);
}
template <typename T>
inline T sinc_deriv_over_x(T s) {
  if constexpr (std::is_same_v<T, ScalarOf<T>>) {
    if (s < static_cast<T>(series::kBelowSq)) return horner<T, kTerms<T>>(s, series::kSincDerivOverX);
  }
  return sinc_deriv_over_x(s, lane_sqrt(s));
}

// (x - sin x)/x^3; 1/6 at 0.
template <typename T>
inline T x_minus_sin_over_cube(T s) {
  return s < lit<T>(series::kBelowSq) ? horner<T, kTerms<T>>(s, series::kXMinusSinOverCube)
                                      : (lit<T>(1.0) - lane_sin(lane_sqrt(s)) / lane_sqrt(s)) / s;
}

// atan(sqrt t)/sqrt t for t >= 0; 1 at 0.
template <typename T>
inline T atan_sqrt_ratio(T t) {
  return t < lit<T>(series::kAtanBelow) ? horner<T, series::kAtanTerms>(t, series::kAtanSqrtRatio)
                                        : lane_atan(lane_sqrt(t)) / lane_sqrt(t);
}

// --- small vector helpers -------------------------------------------------------------

template <typename T>
inline T dot3(const T* a, const T* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}
template <typename T>
inline void cross3(const T* a, const T* b, T* out) {
  const T x = a[1] * b[2] - a[2] * b[1];
  const T y = a[2] * b[0] - a[0] * b[2];
  const T z = a[0] * b[1] - a[1] * b[0];
  out[0] = x;
  out[1] = y;
  out[2] = z;
}
template <typename T>
inline T dot_n(const T* a, const T* b, int64_t n) {
  T s = T();
  for (int64_t i = 0; i < n; ++i) s += a[i] * b[i];
  return s;
}

// --- sinc (scalar.py) -----------------------------------------------------------------

template <typename T>
inline T sinc_value(T x) {
  return sinc_sq_arg(x * x, x);
}
template <typename T>
inline T sinc_derivative(T x) {
  return x * sinc_deriv_over_x(x * x, x);
}

// --- Rodrigues (rotation.py) ------------------------------------------------------------

// A = sinc(theta), B = (1 - cos)/theta^2, C = A'/theta, D = B'/theta.
template <typename T>
struct Rodrigues {
  T a, b, c, d;
};
//
// The series of sinc, (1 - cos)/theta^2 (= sinc(theta / 2)^2 / 2), sinc'/theta and its
// derivative of s = theta^2 (kSincSqArg, kSincDerivOverX, kOneMinusCosDerivOverX), sharing their transcendental
// calls: one sqrt, sin(theta), cos(theta) and sin(theta / 2) at most, instead of four
// sqrt and six sin/cos. B's closed form takes sin(sqrt(s / 4)) / sqrt(s / 4) and
// sqrt(s / 4) == theta / 2 exactly (scaling by 4 is exact, sqrt commutes with it).
template <typename T>
inline auto rodrigues_on_series(T s) {  // bool, or a lane mask
  return s < lit<T>(series::kBelowSq);
}

// The coefficients from s = theta^2 and, off the series (!rodrigues_on_series(s)), x = theta,
// sin_x = sin(x), cos_x = cos(x) (read only with derivatives) and sin_half = sin(x / 2) (read
// only with derivatives or when B is off its series, q >= 1); callers compute the sines and
// cosines one at a time (rodrigues below) or a block at once (vectorized, imgeom_loops.h).
//
// Written for lanes too: with T a vector, each coefficient is its series or its closed form
// selected lane by lane (both computed; the unselected one may be nan).
template <typename T>
inline Rodrigues<T> rodrigues_from(T s, T x, T sin_x, T cos_x, T sin_half, bool derivatives) {
  const T q = s * lit<T>(0.25);  // (theta / 2)^2, for B; on its series whenever s is
  const auto on = rodrigues_on_series(s);
  const T half_sinc =
      rodrigues_on_series(q) ? horner<T, kTerms<T>>(q, series::kSincSqArg) : sin_half / (lit<T>(0.5) * x);
  Rodrigues<T> r;
  r.a = on ? horner<T, kTerms<T>>(s, series::kSincSqArg) : sin_x / x;
  r.b = lit<T>(0.5) * half_sinc * half_sinc;
  if (derivatives) {
    r.c = on ? horner<T, kTerms<T>>(s, series::kSincDerivOverX) : (cos_x - sin_x / x) / (x * x);
    r.d = on ? horner<T, kTerms<T>>(s, series::kOneMinusCosDerivOverX)
             : (sin_x / x - lit<T>(4.0) * sin_half * sin_half / s) / s;
  } else {
    r.c = T();
    r.d = T();
  }
  return r;
}

template <typename T>
inline Rodrigues<T> rodrigues(const T* omega, bool derivatives) {
  const T s = dot3(omega, omega);
  if constexpr (std::is_same_v<T, ScalarOf<T>>) {
    if (rodrigues_on_series(s)) return rodrigues_from(s, T(1), T(0), T(1), T(0), derivatives);
    const T x = std::sqrt(s);
    const bool need_half = derivatives || !rodrigues_on_series(s * static_cast<T>(0.25));
    return rodrigues_from(s, x, std::sin(x), derivatives ? std::cos(x) : T(1),
                          need_half ? std::sin(static_cast<T>(0.5) * x) : T(0), derivatives);
  } else {  // every lane's sines, a vector call each
    const T x = lane_sqrt(s);
    return rodrigues_from(s, x, lane_sin(x), derivatives ? lane_cos(x) : lit<T>(1), lane_sin(lit<T>(0.5) * x),
                          derivatives);
  }
}

// v' = v + A omega x v + B omega x (omega x v)
template <typename T>
inline void rotate_with(const Rodrigues<T>& k, const T* omega, const T* v, T* out) {
  T u[3], w[3];
  cross3(omega, v, u);
  cross3(omega, u, w);
  for (int i = 0; i < 3; ++i) out[i] = v[i] + k.a * u[i] + k.b * w[i];
}

// R = I + A K + B K^2, K = [omega]_x, row by row.
template <typename T>
inline void rotation_matrix_with(const Rodrigues<T>& k, const T* w, T* R) {
  const T K[9] = {T(), -w[2], w[1], w[2], T(), -w[0], -w[1], w[0], T()};
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      const T k2 = K[r * 3 + 0] * K[0 * 3 + c] + K[r * 3 + 1] * K[1 * 3 + c] + K[r * 3 + 2] * K[2 * 3 + c];
      R[r * 3 + c] = (r == c ? lit<T>(1) : T()) + k.a * K[r * 3 + c] + k.b * k2;
    }
}

// (J_omega^T g, R^T g); grad_v = rotate(-omega, g).
template <typename T>
inline void rotate_vjp_with(const Rodrigues<T>& k, const T* omega, const T* v, const T* g, T* g_omega, T* g_v) {
  T u[3], w[3], vxg[3], uxg[3], wxg[3], vxwxg[3];
  cross3(omega, v, u);
  cross3(omega, u, w);
  cross3(v, g, vxg);
  cross3(u, g, uxg);
  cross3(omega, g, wxg);
  cross3(v, wxg, vxwxg);
  const T coef = k.c * dot3(u, g) + k.d * dot3(w, g);
  for (int i = 0; i < 3; ++i) g_omega[i] = k.a * vxg[i] + coef * omega[i] + k.b * (uxg[i] - vxwxg[i]);
  const T minus_omega[3] = {-omega[0], -omega[1], -omega[2]};
  rotate_with(k, minus_omega, g, g_v);  // A, B are even in omega
}

// dv'/domega = A [-v]_x + u (C omega)^T + w (D omega)^T + B ([omega]_x [-v]_x - [u]_x), row by row.
template <typename T>
inline void rotate_jacobian_omega_with(const Rodrigues<T>& k, const T* omega, const T* v, T* J) {
  T u[3], w[3];
  cross3(omega, v, u);
  cross3(omega, u, w);
  const T mv[9] = {T(), v[2], -v[1], -v[2], T(), v[0], v[1], -v[0], T()};  // [-v]_x
  const T K[9] = {T(), -omega[2], omega[1], omega[2], T(), -omega[0], -omega[1], omega[0], T()};
  const T U[9] = {T(), -u[2], u[1], u[2], T(), -u[0], -u[1], u[0], T()};
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      const T kmv = K[r * 3 + 0] * mv[0 * 3 + c] + K[r * 3 + 1] * mv[1 * 3 + c] + K[r * 3 + 2] * mv[2 * 3 + c];
      J[r * 3 + c] = k.a * mv[r * 3 + c] + u[r] * (k.c * omega[c]) + w[r] * (k.d * omega[c]) + k.b * (kmv - U[r * 3 + c]);
    }
}

// dR/domega_k = C w_k K + A E_k + D w_k K^2 + B (E_k K + K E_k); J[(r*3+c)*3 + k].
template <typename T>
inline void rotation_matrix_jacobian_with(const Rodrigues<T>& k, const T* w, T* J) {
  const T K[9] = {T(), -w[2], w[1], w[2], T(), -w[0], -w[1], w[0], T()};
  T K2[9];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c)
      K2[r * 3 + c] = K[r * 3 + 0] * K[0 * 3 + c] + K[r * 3 + 1] * K[1 * 3 + c] + K[r * 3 + 2] * K[2 * 3 + c];
  for (int e = 0; e < 3; ++e) {
    T E[9] = {};  // [e_e]_x
    const T ev[3] = {e == 0 ? lit<T>(1) : T(), e == 1 ? lit<T>(1) : T(), e == 2 ? lit<T>(1) : T()};
    E[1] = -ev[2]; E[2] = ev[1]; E[3] = ev[2]; E[5] = -ev[0]; E[6] = -ev[1]; E[7] = ev[0];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) {
        T ek = T(), ke = T();
        for (int j = 0; j < 3; ++j) {
          ek += E[r * 3 + j] * K[j * 3 + c];
          ke += K[r * 3 + j] * E[j * 3 + c];
        }
        J[(r * 3 + c) * 3 + e] =
            k.c * w[e] * K[r * 3 + c] + k.a * E[r * 3 + c] + k.d * w[e] * K2[r * 3 + c] + k.b * (ek + ke);
      }
  }
}

// sum_ij G_ij dR_ij/domega = (C <G,K> + D <G,K^2>) omega + A vee(G) + B vee(G K^T + K^T G).
template <typename T>
inline void rotation_matrix_vjp_with(const Rodrigues<T>& k, const T* w, const T* G, T* out) {
  const T K[9] = {T(), -w[2], w[1], w[2], T(), -w[0], -w[1], w[0], T()};
  T gk = T(), gk2 = T(), S[9];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      T k2 = T(), s = T();
      for (int j = 0; j < 3; ++j) {
        k2 += K[r * 3 + j] * K[j * 3 + c];
        s += G[r * 3 + j] * K[c * 3 + j] + K[j * 3 + r] * G[j * 3 + c];  // (G K^T + K^T G)_rc
      }
      gk += G[r * 3 + c] * K[r * 3 + c];
      gk2 += G[r * 3 + c] * k2;
      S[r * 3 + c] = s;
    }
  const T coef = k.c * gk + k.d * gk2;
  const T veeG[3] = {G[7] - G[5], G[2] - G[6], G[3] - G[1]};
  const T veeS[3] = {S[7] - S[5], S[2] - S[6], S[3] - S[1]};
  for (int i = 0; i < 3; ++i) out[i] = coef * w[i] + k.a * veeG[i] + k.b * veeS[i];
}

// --- dehomogenization (projection.py) ---------------------------------------------------

// D^T g = (g/w, -(g . x~)/w) with x~ = h[:2] * (1/w), as the torch path rounds it.
template <typename T>
inline void dehomogenize_vjp(const T* h, const T* g, T* q) {
  const T inv_w = lit<T>(1) / h[2];
  const T p0 = h[0] * inv_w, p1 = h[1] * inv_w;
  const T s0 = g[0] * inv_w, s1 = g[1] * inv_w;
  q[0] = s0;
  q[1] = s1;
  q[2] = -(s0 * p0 + s1 * p1);
}

// D = [[1/w, 0, -x~/w], [0, 1/w, -y~/w]], row by row (2 x 3).
template <typename T>
inline void dehomogenize_jacobian(const T* h, T* D) {
  const T inv_w = lit<T>(1) / h[2];
  const T p0 = h[0] * inv_w, p1 = h[1] * inv_w;
  D[0] = inv_w; D[1] = T(); D[2] = -p0 * inv_w;
  D[3] = T(); D[4] = inv_w; D[5] = -p1 * inv_w;
}

// h = M x, M (3 x K) row by row: the homogeneous image point of the projective ops.
template <typename T, int K>
inline void projective_homogeneous(const T* M, const T* x, T* h) {
  for (int r = 0; r < 3; ++r) {
    T s = T();
    for (int j = 0; j < K; ++j) s += M[r * K + j] * x[j];
    h[r] = s;
  }
}

// x~ = dehom(M x), M (3 x K) row by row.
template <typename T, int K>
inline void projective_value(const T* M, const T* x, T* out) {
  T h[3];
  projective_homogeneous<T, K>(M, x, h);
  out[0] = h[0] / h[2];
  out[1] = h[1] / h[2];
}

template <typename T, int K>
inline void projective_vjp(const T* M, const T* x, const T* g, T* g_M, T* g_x) {
  T h[3], q[3];
  projective_homogeneous<T, K>(M, x, h);
  dehomogenize_vjp(h, g, q);
  for (int r = 0; r < 3; ++r)
    for (int j = 0; j < K; ++j) g_M[r * K + j] = q[r] * x[j];
  for (int j = 0; j < K; ++j) g_x[j] = M[0 * K + j] * q[0] + M[1 * K + j] * q[1] + M[2 * K + j] * q[2];
}

// J_M[r][c*K + j] = D[r][c] x_j (m = vec(M^T)); J_x = D M.
template <typename T, int K>
inline void projective_jacobians(const T* M, const T* x, T* out, T* J_M, T* J_x) {
  T h[3], D[6];
  projective_homogeneous<T, K>(M, x, h);
  out[0] = h[0] / h[2];
  out[1] = h[1] / h[2];
  dehomogenize_jacobian(h, D);
  for (int r = 0; r < 2; ++r) {
    // D[r][1 - r] is a structural zero: its block of J_M is written 0, not 0 * x (nan for x = inf).
    for (int c = 0; c < 3; ++c)
      for (int j = 0; j < K; ++j) J_M[r * 3 * K + c * K + j] = c == 1 - r ? T() : D[r * 3 + c] * x[j];
    for (int j = 0; j < K; ++j)
      J_x[r * K + j] = D[r * 3 + 0] * M[0 * K + j] + D[r * 3 + 1] * M[1 * K + j] + D[r * 3 + 2] * M[2 * K + j];
  }
}

// --- x~ = dehom(R(omega) X + t) ---------------------------------------------------------------

// The *_with forms take the Rodrigues coefficients of omega (without / with derivatives).
template <typename T>
inline void normalized_value_with(const Rodrigues<T>& k, const T* omega, const T* t, const T* X, T* out) {
  T h[3];
  rotate_with(k, omega, X, h);
  for (int i = 0; i < 3; ++i) h[i] += t[i];
  out[0] = h[0] / h[2];
  out[1] = h[1] / h[2];
}

template <typename T>
inline void normalized_vjp_with(const Rodrigues<T>& k, const T* omega, const T* t, const T* X, const T* g,
                                T* g_omega, T* g_t, T* g_X) {
  T h[3];
  rotate_with(k, omega, X, h);
  for (int i = 0; i < 3; ++i) h[i] += t[i];
  dehomogenize_vjp(h, g, g_t);
  rotate_vjp_with(k, omega, X, g_t, g_omega, g_X);
}

// The left Jacobian of SO(3), J_l(w) = I + B [w]x + E [w]x^2 with B = (1 - cos theta) / theta^2
// (k.b) and E = (theta - sin theta) / theta^3, smooth at 0 and regular at pi. It gives the
// Jacobian of a rotated point as d(R(w) v)/dw = -[R v]x J_l(w), equal to section 6's
// d(R v)/d omega (tests compare the two paths): 9 numbers once per camera, then per point
// two cross products and a 2x3 by 3x3 product instead of section 6's per-point products.
template <typename T>
inline void left_jacobian_with(const Rodrigues<T>& k, const T* w, T* Jl) {
  const T s = dot3(w, w);
  // E = (1 - A) / theta^2 off the series: k.a is sin(theta) / theta already (one sine fewer).
  const T e =
      rodrigues_on_series(s) ? horner<T, kTerms<T>>(s, series::kXMinusSinOverCube) : (lit<T>(1) - k.a) / s;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) Jl[r * 3 + c] = (r == c ? lit<T>(1) - e * s : T()) + e * w[r] * w[c];  // I + E W^2
  Jl[1] -= k.b * w[2];  // + B W, W = [w]x
  Jl[2] += k.b * w[1];
  Jl[3] += k.b * w[2];
  Jl[5] -= k.b * w[0];
  Jl[6] -= k.b * w[1];
  Jl[7] += k.b * w[0];
}

// dehom(R X + t) (out, 2), Q = J_omega J_l^-1 and J_t (2x3 each) and, when J_X is not null,
// J_X = J_t R, from a camera's R: Q row r = (u x D_r)^T, u = R X, D = J_t the dehomogenization
// Jacobian (eq. 24). Q is J_omega before the camera's J_l: a solver that only needs sums of
// J^T J over a camera's points applies J_l once to the sums (refine_loops.h).
template <typename T>
inline void normalized_jacobians_before_Jl(const T* R, const T* t, const T* X, T* out, T* Q, T* J_t, T* J_X) {
  T u[3], h[3];
  for (int r = 0; r < 3; ++r) {
    u[r] = R[r * 3] * X[0] + R[r * 3 + 1] * X[1] + R[r * 3 + 2] * X[2];
    h[r] = u[r] + t[r];
  }
  out[0] = h[0] / h[2];
  out[1] = h[1] / h[2];
  dehomogenize_jacobian(h, J_t);
  for (int r = 0; r < 2; ++r) {
    cross3(u, J_t + 3 * r, Q + 3 * r);
    if (J_X)
      for (int c = 0; c < 3; ++c)
        J_X[r * 3 + c] = J_t[r * 3] * R[c] + J_t[r * 3 + 1] * R[3 + c] + J_t[r * 3 + 2] * R[6 + c];
  }
}
// The same with J_omega = Q J_l, from a camera's R and J_l (left_jacobian_with).
template <typename T>
inline void normalized_jacobians_with_Jl(const T* R, const T* Jl, const T* t, const T* X, T* out, T* J_omega, T* J_t,
                                         T* J_X) {
  T Q[6];
  normalized_jacobians_before_Jl(R, t, X, out, Q, J_t, J_X);
  for (int r = 0; r < 2; ++r) {
    const T* q = Q + 3 * r;
    for (int c = 0; c < 3; ++c) J_omega[r * 3 + c] = q[0] * Jl[c] + q[1] * Jl[3 + c] + q[2] * Jl[6 + c];
  }
}

template <typename T>
inline void normalized_jacobians_with(const Rodrigues<T>& k, const T* omega, const T* t, const T* X, T* out,
                                      T* J_omega, T* J_t, T* J_X) {
  T R[9], Jl[9];
  rotation_matrix_with(k, omega, R);
  left_jacobian_with(k, omega, Jl);
  normalized_jacobians_with_Jl(R, Jl, t, X, out, J_omega, J_t, J_X);
}

// --- the BAL camera (projection.py): camera = (w, t, f, k1, k2) --------------------------------

// p = -dehom(R(w) X + t), r2 = |p|^2, d = 1 + k1 r2 + k2 r2^2 and Jp = f (d I + 2 (k1 + 2 k2 r2) p p^T).
template <typename T>
struct BalPoint {
  T h[3], p[2], r2, d, Jp[4];
};
template <typename T>
inline BalPoint<T> bal_point(const Rodrigues<T>& k, const T* camera, const T* X) {
  BalPoint<T> b;
  rotate_with(k, camera, X, b.h);
  for (int i = 0; i < 3; ++i) b.h[i] += camera[3 + i];
  b.p[0] = -(b.h[0] / b.h[2]);
  b.p[1] = -(b.h[1] / b.h[2]);
  const T f = camera[6], k1 = camera[7], k2 = camera[8];
  b.r2 = b.p[0] * b.p[0] + b.p[1] * b.p[1];
  b.d = lit<T>(1) + b.r2 * (k1 + k2 * b.r2);
  const T slope = lit<T>(2) * (k1 + lit<T>(2) * k2 * b.r2);
  for (int r = 0; r < 2; ++r)
    for (int c = 0; c < 2; ++c) b.Jp[r * 2 + c] = f * ((r == c ? b.d : T()) + slope * (b.p[r] * b.p[c]));
  return b;
}
template <typename T>
inline void bal_value_with(const Rodrigues<T>& k, const T* camera, const T* X, T* out) {
  const BalPoint<T> b = bal_point(k, camera, X);
  out[0] = camera[6] * b.d * b.p[0];
  out[1] = camera[6] * b.d * b.p[1];
}
// J_camera (2 x 9) = [-Jp J_w(x_n), -Jp J_t(x_n), d p, f r2 p, f r2^2 p]; J_X = -Jp J_X(x_n).
template <typename T>
inline void bal_jacobians_with(const Rodrigues<T>& k, const T* camera, const T* X, T* out, T* J_camera, T* J_X) {
  const BalPoint<T> b = bal_point(k, camera, X);
  T xn[2], Jw[6], Jt[6], Jx[6];
  normalized_jacobians_with(k, camera, camera + 3, X, xn, Jw, Jt, Jx);
  const T f = camera[6];
  for (int r = 0; r < 2; ++r) {
    out[r] = f * b.d * b.p[r];
    for (int c = 0; c < 3; ++c) {
      J_camera[r * 9 + c] = -(b.Jp[r * 2] * Jw[c] + b.Jp[r * 2 + 1] * Jw[3 + c]);
      J_camera[r * 9 + 3 + c] = -(b.Jp[r * 2] * Jt[c] + b.Jp[r * 2 + 1] * Jt[3 + c]);
      J_X[r * 3 + c] = -(b.Jp[r * 2] * Jx[c] + b.Jp[r * 2 + 1] * Jx[3 + c]);
    }
    J_camera[r * 9 + 6] = b.d * b.p[r];
    J_camera[r * 9 + 7] = f * b.r2 * b.p[r];
    J_camera[r * 9 + 8] = f * b.r2 * b.r2 * b.p[r];
  }
}
template <typename T>
inline void bal_vjp_with(const Rodrigues<T>& k, const T* camera, const T* X, const T* g, T* g_camera, T* g_X) {
  const BalPoint<T> b = bal_point(k, camera, X);
  // (dpred/dx_n)^T g with x_n = -p; Jp is symmetric.
  const T q[2] = {-(b.Jp[0] * g[0] + b.Jp[1] * g[1]), -(b.Jp[2] * g[0] + b.Jp[3] * g[1])};
  T q_h[3];
  dehomogenize_vjp(b.h, q, q_h);
  rotate_vjp_with(k, camera, X, q_h, g_camera, g_X);
  for (int i = 0; i < 3; ++i) g_camera[3 + i] = q_h[i];
  const T f = camera[6], g_dot_p = g[0] * b.p[0] + g[1] * b.p[1];
  g_camera[6] = b.d * g_dot_p;
  g_camera[7] = f * b.r2 * g_dot_p;
  g_camera[8] = f * b.r2 * b.r2 * g_dot_p;
}

// --- affine (affine.py): v' = A v + t, A (m x n) ------------------------------------------------

template <typename T>
inline void affine_value(const T* A, const T* t, const T* v, T* out, int64_t m, int64_t n) {
  for (int64_t i = 0; i < m; ++i) out[i] = dot_n(A + i * n, v, n) + t[i];
}
template <typename T>
inline void affine_vjp(const T* A, const T* v, const T* g, T* g_A, T* g_t, T* g_v, int64_t m, int64_t n) {
  for (int64_t i = 0; i < m; ++i) {
    for (int64_t j = 0; j < n; ++j) g_A[i * n + j] = g[i] * v[j];
    g_t[i] = g[i];
  }
  for (int64_t j = 0; j < n; ++j) {
    T s = T();
    for (int64_t i = 0; i < m; ++i) s += A[i * n + j] * g[i];
    g_v[j] = s;
  }
}
template <typename T>
inline void affine_jacobians(const T* A, const T* t, const T* v, T* out, T* J_A, T* J_t, T* J_v, int64_t m,
                             int64_t n) {
  affine_value(A, t, v, out, m, n);
  for (int64_t i = 0; i < m; ++i) {
    for (int64_t c = 0; c < m * n; ++c) J_A[i * m * n + c] = T();
    for (int64_t j = 0; j < n; ++j) J_A[i * m * n + i * n + j] = v[j];
    for (int64_t c = 0; c < m; ++c) J_t[i * m + c] = i == c ? lit<T>(1) : T();
    for (int64_t j = 0; j < n; ++j) J_v[i * n + j] = A[i * n + j];
  }
}

// --- norm (norm.py) -------------------------------------------------------------------------------

// 2^floor(log2 x) for x > 0, exactly: a normal x with its mantissa bits cleared (no log2 and
// exp2 calls); libm's form for the rest (subnormal, 0: 0, inf, nan). Lanes: the bit trick in
// every lane, libm's form in the lanes that need it.
template <typename T>
inline T power_of_two_floor(T x) {
  using S = ScalarOf<T>;
  using Bits = std::conditional_t<sizeof(S) == 4, uint32_t, uint64_t>;
  constexpr int kMantissa = std::numeric_limits<S>::digits - 1;
  if constexpr (std::is_same_v<T, S>) {
    if (!std::isnormal(x)) return std::exp2(std::floor(std::log2(x)));
    Bits bits;
    std::memcpy(&bits, &x, sizeof(T));
    bits &= ~((Bits(1) << kMantissa) - 1);
    std::memcpy(&x, &bits, sizeof(T));
    return x;
  } else {
    typedef Bits BitLanes __attribute__((vector_size(sizeof(T))));
    BitLanes bits;
    std::memcpy(&bits, &x, sizeof(T));
    bits &= ~((Bits(1) << kMantissa) - 1);
    T y;
    std::memcpy(&y, &bits, sizeof(T));
    for (int l = 0; l < kLanesOf<T>; ++l)
      if (!std::isnormal(x[l])) y[l] = std::exp2(std::floor(std::log2(x[l])));
    return y;
  }
}

// 2^k with max |v_i| / 2^k in [1, 2): dividing by it is exact, and the squares of the scaled
// entries neither overflow nor underflow. 1 when v is 0 or not finite (nothing to scale).
template <typename T>
inline T power_of_two_scale(const T* v, int64_t n) {
  T largest = T();
  for (int64_t i = 0; i < n; ++i) largest = lane_max(largest, lane_abs(v[i]));
  using S = ScalarOf<T>;
  const auto scalable = (largest > T()) & (largest <= lit<T>(std::numeric_limits<S>::max()));
  // 1 in the lanes not scaled, so that power_of_two_floor never sees 0, inf or nan there.
  const T safe = scalable ? largest : lit<T>(1);
  return scalable ? power_of_two_floor(safe) : lit<T>(1);
}

// ||v||, without overflow or underflow of the squares.
template <typename T>
inline T norm_value(const T* v, int64_t n) {
  const T scale = power_of_two_scale(v, n);
  T s = T();
  for (int64_t i = 0; i < n; ++i) {
    const T u = v[i] / scale;
    s += u * u;
  }
  return scale * lane_sqrt(s);
}
// g * v / ||v||, zero subgradient at v = 0; out may be a Jacobian row (g = 1).
template <typename T>
inline void norm_vjp(const T* v, T g, T* out, int64_t n) {
  const T norm = norm_value(v, n);
  for (int64_t i = 0; i < n; ++i) out[i] = norm > T() ? g * (v[i] / norm) : T();
}

// --- homogeneous (homogeneous.py) -------------------------------------------------------------------

// Sign-flipped, rescaled (a, b) of v_bar = (a, b) and the scalars of v = 2 g b: every
// quantity is of u = v_bar / scale (scale = 2^k, exact), the Jacobian divides by scale.
template <typename T>
struct Parameterization {
  T scale, sign, g, phi_sq, rho_sq;
};
template <typename T>
inline Parameterization<T> parameterization_parts(const T* v_bar, int64_t n) {
  Parameterization<T> p;
  T largest = T();
  for (int64_t i = 0; i < n; ++i) largest = lane_max(largest, lane_abs(v_bar[i]));
  // As the torch path: 2^floor(log2(max |v_i|)), which is 0 (nan result) for a zero vector.
  p.scale = power_of_two_floor(largest);
  p.sign = v_bar[0] < T() ? lit<T>(-1) : lit<T>(1);
  const T a = p.sign * (v_bar[0] / p.scale);
  const T a_sq = a * a;
  T b_sq = T();
  for (int64_t i = 1; i < n; ++i) {
    const T b = p.sign * (v_bar[i] / p.scale);
    b_sq += b * b;
  }
  const auto near = b_sq <= a_sq;
  const T a_safe = near ? a : lit<T>(1);
  const T ratio = (near ? b_sq : T()) / (a_safe * a_safe);
  const T g_near = atan_sqrt_ratio(ratio);
  const T b_norm_far = lane_sqrt(near ? lit<T>(1) : b_sq);
  const T phi_far = lane_atan2(b_norm_far, a);
  p.g = near ? g_near / a_safe : phi_far / b_norm_far;
  p.phi_sq = near ? ratio * g_near * g_near : phi_far * phi_far;
  p.rho_sq = a_sq + b_sq;
  return p;
}
// E / rho^3 with E = 4 F(2 phi) / sinc(phi)^3.
template <typename T>
inline T curvature_term(const Parameterization<T>& p) {
  const T sinc_phi = sinc_sq_arg(p.phi_sq);
  const T e = lit<T>(4) * x_minus_sin_over_cube(lit<T>(4) * p.phi_sq) / (sinc_phi * sinc_phi * sinc_phi);
  return e / (p.rho_sq * lane_sqrt(p.rho_sq));
}
template <typename T>
inline void parameterize_value(const T* v_bar, T* out, int64_t n) {
  const Parameterization<T> p = parameterization_parts(v_bar, n);
  for (int64_t i = 1; i < n; ++i) out[i - 1] = lit<T>(2) * p.g * (p.sign * (v_bar[i] / p.scale));
}
template <typename T>
inline void parameterize_vjp(const T* v_bar, const T* g, T* out, int64_t n) {
  const Parameterization<T> p = parameterization_parts(v_bar, n);
  const T curv = curvature_term(p);
  const T sign_over_scale = p.sign / p.scale;
  T b_dot_g = T();
  for (int64_t i = 1; i < n; ++i) b_dot_g += (p.sign * (v_bar[i] / p.scale)) * g[i - 1];
  out[0] = sign_over_scale * (lit<T>(-2) * b_dot_g / p.rho_sq);
  for (int64_t i = 1; i < n; ++i)
    out[i] = sign_over_scale *
             (lit<T>(2) * p.g * g[i - 1] - lit<T>(2) * curv * b_dot_g * (p.sign * (v_bar[i] / p.scale)));
}
// J (n-1 x n): [i][0] = -2 b_i / rho^2, [i][1+j] = 2 g d_ij - 2 curv b_i b_j, times sign / scale.
template <typename T>
inline void parameterize_jacobians(const T* v_bar, T* out, T* J, int64_t n) {
  const Parameterization<T> p = parameterization_parts(v_bar, n);
  const T curv = curvature_term(p);
  const T sign_over_scale = p.sign / p.scale;
  for (int64_t i = 1; i < n; ++i) {
    const T b_i = p.sign * (v_bar[i] / p.scale);
    out[i - 1] = lit<T>(2) * p.g * b_i;
    J[(i - 1) * n] = sign_over_scale * (lit<T>(-2) * b_i / p.rho_sq);
    for (int64_t j = 1; j < n; ++j) {
      const T b_j = p.sign * (v_bar[j] / p.scale);
      J[(i - 1) * n + j] = sign_over_scale * ((i == j ? lit<T>(2) * p.g : T()) - lit<T>(2) * curv * b_i * b_j);
    }
  }
}

// v_bar = (cos(theta/2), sinc(theta/2)/2 v), v of size m = n - 1.
template <typename T>
inline void deparameterize_value(const T* v, T* out, int64_t m) {
  const T theta_sq = dot_n(v, v, m);
  out[0] = cos_sq_arg(lit<T>(0.25) * theta_sq);  // cos(theta / 2)
  const T half_sinc = sinc_sq_arg(lit<T>(0.25) * theta_sq);
  for (int64_t i = 0; i < m; ++i) out[i + 1] = lit<T>(0.5) * half_sinc * v[i];
}
template <typename T>
inline void deparameterize_vjp(const T* v, const T* g, T* out, int64_t m) {
  const T theta_sq = dot_n(v, v, m);
  const T half_sinc = sinc_sq_arg(lit<T>(0.25) * theta_sq);
  const T sdx = sinc_deriv_over_x(lit<T>(0.25) * theta_sq);
  const T v_dot_gb = dot_n(v, g + 1, m);
  for (int64_t i = 0; i < m; ++i)
    out[i] = lit<T>(-0.25) * half_sinc * g[0] * v[i] + lit<T>(0.5) * half_sinc * g[i + 1] +
             lit<T>(0.125) * sdx * v_dot_gb * v[i];
}
// J (n x m): row 0 = -sinc(theta/2) v^T / 4; rows 1.. = sinc(theta/2)/2 I + sinc'(theta/2)/(4 theta) v v^T.
template <typename T>
inline void deparameterize_jacobians(const T* v, T* out, T* J, int64_t m) {
  deparameterize_value(v, out, m);
  const T theta_sq = dot_n(v, v, m);
  const T half_sinc = sinc_sq_arg(lit<T>(0.25) * theta_sq);
  const T sdx = lit<T>(0.125) * sinc_deriv_over_x(lit<T>(0.25) * theta_sq);
  for (int64_t j = 0; j < m; ++j) J[j] = lit<T>(-0.25) * half_sinc * v[j];
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = 0; j < m; ++j)
      J[(i + 1) * m + j] = (i == j ? lit<T>(0.5) * half_sinc : T()) + sdx * (v[i] * v[j]);
}

// Wrap of eq. 4: wrap(v) = f v, d wrap / dv = f I + c v v^T.
template <typename T>
inline void wrap_scalars(const T* v, int64_t m, T* factor, T* slope) {
  const T theta = norm_value(v, m);
  const T pi = lit<T>(kPi), two_pi = lit<T>(2.0 * kPi);
  const auto wraps = theta > pi;
  const T turns = per_lane((theta - pi) / two_pi, [](ScalarOf<T> x) { return std::ceil(x); });
  *factor = wraps ? lit<T>(1) - two_pi * turns / theta : lit<T>(1);
  *slope = wraps ? two_pi * turns / (theta * theta * theta) : T();
}
template <typename T>
inline void normalize_value(const T* v, T* out, int64_t m) {
  T f, c;
  wrap_scalars(v, m, &f, &c);
  for (int64_t i = 0; i < m; ++i) out[i] = f * v[i];
}
template <typename T>
inline void normalize_vjp(const T* v, const T* g, T* out, int64_t m) {
  T f, c;
  wrap_scalars(v, m, &f, &c);
  const T vg = dot_n(v, g, m);
  for (int64_t i = 0; i < m; ++i) out[i] = f * g[i] + c * vg * v[i];
}
template <typename T>
inline void normalize_jacobians(const T* v, T* out, T* J, int64_t m) {
  T f, c;
  wrap_scalars(v, m, &f, &c);
  for (int64_t i = 0; i < m; ++i) {
    out[i] = f * v[i];
    for (int64_t j = 0; j < m; ++j) J[i * m + j] = (i == j ? f : T()) + c * (v[i] * v[j]);
  }
}

// --- the ops, declared for the kernel templates (imgeom_ops.h) ------------------------------
//
// Each struct names the op and its tensor arguments exactly as torch_imgeom declares them
// (kArgs: "name:dims;..." with dims a comma list of sizes and symbols; kMinSizes:
// "symbol:least,..."), gives the value's trailing shape, and maps one batch element:
//   value(e, out), vjp(e, grad, grads), jacobians(e, out, jacs)
// where e.in[j] points at input j's row, e.dims holds the symbols' sizes in the order they
// first appear in kArgs, and e.k holds the Rodrigues coefficients of e.in[0] for ops with
// kRodrigues (computed a block at a time, vectorized). tests/test_contracts.py checks that every
// declaration agrees with its Python Op.

template <typename T, size_t N>
struct Elem {
  std::array<const T*, N> in;
  const int64_t* dims;
  Rodrigues<T> k;
};

struct OpTraits {
  static constexpr const char* kMinSizes = "";
  static constexpr bool kRodrigues = false;
  static constexpr bool kElementwise = false;
  // value, vjp and jacobians are written for lanes too (T a vector: imgeom_lanes.h), so the
  // kernels run them W elements at a time (imgeom_lane_loops.h).
  static constexpr bool kLanes = false;
  // Whether the Jacobian kernel runs in lanes too (given kLanes): not where the Jacobians' rows,
  // scattered from lanes entry by entry, cost more than the lanes save.
  static constexpr bool kLanesJacobians = true;
};

struct SincOp : OpTraits {
  static constexpr const char* kName = "sinc";
  static constexpr const char* kArgs = "x:";
  static constexpr size_t kArity = 1;
  static constexpr bool kElementwise = true;
  static constexpr bool kLanes = true;
  static std::vector<int64_t> out_tail(const int64_t*) { return {}; }
  template <typename T> static void value(const Elem<T, 1>& e, T* out) { *out = sinc_value(*e.in[0]); }
  template <typename T> static void vjp(const Elem<T, 1>& e, const T* g, T* const* grads) {
    grads[0][0] = *g * sinc_derivative(*e.in[0]);
  }
  template <typename T> static void jacobians(const Elem<T, 1>& e, T* out, T* const* jacs) {
    *out = sinc_value(*e.in[0]);
    jacs[0][0] = sinc_derivative(*e.in[0]);
  }
};

struct ParameterizeHomogeneousOp : OpTraits {
  static constexpr bool kLanes = true;
  static constexpr const char* kName = "parameterize_homogeneous";
  static constexpr const char* kArgs = "v_bar:n";
  static constexpr const char* kMinSizes = "n:2";
  static constexpr size_t kArity = 1;
  static std::vector<int64_t> out_tail(const int64_t* d) { return {d[0] - 1}; }
  template <typename T> static void value(const Elem<T, 1>& e, T* out) { parameterize_value(e.in[0], out, e.dims[0]); }
  template <typename T> static void vjp(const Elem<T, 1>& e, const T* g, T* const* grads) {
    parameterize_vjp(e.in[0], g, grads[0], e.dims[0]);
  }
  template <typename T> static void jacobians(const Elem<T, 1>& e, T* out, T* const* jacs) {
    parameterize_jacobians(e.in[0], out, jacs[0], e.dims[0]);
  }
};

struct DeparameterizeHomogeneousOp : OpTraits {
  static constexpr bool kLanes = true;
  static constexpr const char* kName = "deparameterize_homogeneous";
  static constexpr const char* kArgs = "v:n-1";
  static constexpr const char* kMinSizes = "n-1:1";
  static constexpr size_t kArity = 1;
  static std::vector<int64_t> out_tail(const int64_t* d) { return {d[0] + 1}; }
  template <typename T> static void value(const Elem<T, 1>& e, T* out) { deparameterize_value(e.in[0], out, e.dims[0]); }
  template <typename T> static void vjp(const Elem<T, 1>& e, const T* g, T* const* grads) {
    deparameterize_vjp(e.in[0], g, grads[0], e.dims[0]);
  }
  template <typename T> static void jacobians(const Elem<T, 1>& e, T* out, T* const* jacs) {
    deparameterize_jacobians(e.in[0], out, jacs[0], e.dims[0]);
  }
};

struct NormalizeHomogeneousParameterOp : OpTraits {
  static constexpr bool kLanes = true;
  static constexpr const char* kName = "normalize_homogeneous_parameter";
  static constexpr const char* kArgs = "v:m";
  static constexpr const char* kMinSizes = "m:1";
  static constexpr size_t kArity = 1;
  static std::vector<int64_t> out_tail(const int64_t* d) { return {d[0]}; }
  template <typename T> static void value(const Elem<T, 1>& e, T* out) { normalize_value(e.in[0], out, e.dims[0]); }
  template <typename T> static void vjp(const Elem<T, 1>& e, const T* g, T* const* grads) {
    normalize_vjp(e.in[0], g, grads[0], e.dims[0]);
  }
  template <typename T> static void jacobians(const Elem<T, 1>& e, T* out, T* const* jacs) {
    normalize_jacobians(e.in[0], out, jacs[0], e.dims[0]);
  }
};

struct VectorNormOp : OpTraits {
  static constexpr bool kLanes = true;
  static constexpr const char* kName = "vector_norm";
  static constexpr const char* kArgs = "v:n";
  static constexpr size_t kArity = 1;
  static std::vector<int64_t> out_tail(const int64_t*) { return {}; }
  template <typename T> static void value(const Elem<T, 1>& e, T* out) { *out = norm_value(e.in[0], e.dims[0]); }
  template <typename T> static void vjp(const Elem<T, 1>& e, const T* g, T* const* grads) {
    norm_vjp(e.in[0], *g, grads[0], e.dims[0]);
  }
  template <typename T> static void jacobians(const Elem<T, 1>& e, T* out, T* const* jacs) {
    *out = norm_value(e.in[0], e.dims[0]);
    norm_vjp(e.in[0], lit<T>(1), jacs[0], e.dims[0]);
  }
};

// dehom(M x) for a 3 x K matrix M: the camera (K = 4) and the homography (K = 3).
template <int K>
struct ProjectiveOp : OpTraits {
  static constexpr size_t kArity = 2;
  // A dozen flops per element: lanes pay only since rows move by shuffles (load_rows, forward
  // 0.98-1.39x, forward+backward 0.99-1.13x). Their Jacobians in lanes lost (0.68-0.99x) with
  // rows of 8 and 24 entries going out lane by lane, and still do not pay in pieces of W
  // (store_pieces: float 1.02-1.12x, double 0.79-0.93x), so they run one element at a time
  // (benchmarks/ops/profile.md).
  static constexpr bool kLanes = true;
  static constexpr bool kLanesJacobians = false;
  static std::vector<int64_t> out_tail(const int64_t*) { return {2}; }
  template <typename T> static void value(const Elem<T, 2>& e, T* out) {
    projective_value<T, K>(e.in[0], e.in[1], out);
  }
  template <typename T> static void vjp(const Elem<T, 2>& e, const T* g, T* const* grads) {
    projective_vjp<T, K>(e.in[0], e.in[1], g, grads[0], grads[1]);
  }
  template <typename T> static void jacobians(const Elem<T, 2>& e, T* out, T* const* jacs) {
    projective_jacobians<T, K>(e.in[0], e.in[1], out, jacs[0], jacs[1]);
  }
};
struct ProjectPointsOp : ProjectiveOp<4> {
  static constexpr const char* kName = "project_points";
  static constexpr const char* kArgs = "P:3,4;X:4";
};
struct ApplyHomographyOp : ProjectiveOp<3> {
  static constexpr const char* kName = "apply_homography";
  static constexpr const char* kArgs = "H:3,3;x:3";
};

struct AffineTransformOp : OpTraits {
  static constexpr bool kLanes = true;
  static constexpr const char* kName = "affine_transform";
  static constexpr const char* kArgs = "A:m,n;t:m;v:n";
  static constexpr size_t kArity = 3;
  static std::vector<int64_t> out_tail(const int64_t* d) { return {d[0]}; }
  template <typename T> static void value(const Elem<T, 3>& e, T* out) {
    affine_value(e.in[0], e.in[1], e.in[2], out, e.dims[0], e.dims[1]);
  }
  template <typename T> static void vjp(const Elem<T, 3>& e, const T* g, T* const* grads) {
    affine_vjp(e.in[0], e.in[2], g, grads[0], grads[1], grads[2], e.dims[0], e.dims[1]);
  }
  template <typename T> static void jacobians(const Elem<T, 3>& e, T* out, T* const* jacs) {
    affine_jacobians(e.in[0], e.in[1], e.in[2], out, jacs[0], jacs[1], jacs[2], e.dims[0], e.dims[1]);
  }
};

struct RotateAngleAxisOp : OpTraits {
  static constexpr const char* kName = "rotate_angle_axis";
  static constexpr const char* kArgs = "omega:3;v:3";
  static constexpr size_t kArity = 2;
  static constexpr bool kRodrigues = true;
  static constexpr bool kLanes = true;
  static std::vector<int64_t> out_tail(const int64_t*) { return {3}; }
  template <typename T> static void value(const Elem<T, 2>& e, T* out) { rotate_with(e.k, e.in[0], e.in[1], out); }
  template <typename T> static void vjp(const Elem<T, 2>& e, const T* g, T* const* grads) {
    rotate_vjp_with(e.k, e.in[0], e.in[1], g, grads[0], grads[1]);
  }
  template <typename T> static void jacobians(const Elem<T, 2>& e, T* out, T* const* jacs) {
    rotate_with(e.k, e.in[0], e.in[1], out);
    rotate_jacobian_omega_with(e.k, e.in[0], e.in[1], jacs[0]);
    rotation_matrix_with(e.k, e.in[0], jacs[1]);
  }
};

struct AngleAxisToRotationMatrixOp : OpTraits {
  static constexpr const char* kName = "angle_axis_to_rotation_matrix";
  static constexpr const char* kArgs = "omega:3";
  static constexpr size_t kArity = 1;
  static constexpr bool kRodrigues = true;
  static constexpr bool kLanes = true;
  static std::vector<int64_t> out_tail(const int64_t*) { return {3, 3}; }
  template <typename T> static void value(const Elem<T, 1>& e, T* out) { rotation_matrix_with(e.k, e.in[0], out); }
  template <typename T> static void vjp(const Elem<T, 1>& e, const T* g, T* const* grads) {
    rotation_matrix_vjp_with(e.k, e.in[0], g, grads[0]);
  }
  template <typename T> static void jacobians(const Elem<T, 1>& e, T* out, T* const* jacs) {
    rotation_matrix_with(e.k, e.in[0], out);
    rotation_matrix_jacobian_with(e.k, e.in[0], jacs[0]);
  }
};

struct ProjectPointsNormalizedOp : OpTraits {
  static constexpr const char* kName = "project_points_normalized";
  static constexpr const char* kArgs = "omega:3;t:3;X:3";
  static constexpr size_t kArity = 3;
  static constexpr bool kRodrigues = true;
  static constexpr bool kLanes = true;
  static std::vector<int64_t> out_tail(const int64_t*) { return {2}; }
  template <typename T> static void value(const Elem<T, 3>& e, T* out) {
    normalized_value_with(e.k, e.in[0], e.in[1], e.in[2], out);
  }
  template <typename T> static void vjp(const Elem<T, 3>& e, const T* g, T* const* grads) {
    normalized_vjp_with(e.k, e.in[0], e.in[1], e.in[2], g, grads[0], grads[1], grads[2]);
  }
  template <typename T> static void jacobians(const Elem<T, 3>& e, T* out, T* const* jacs) {
    normalized_jacobians_with(e.k, e.in[0], e.in[1], e.in[2], out, jacs[0], jacs[1], jacs[2]);
  }
};

struct ProjectPointsBalOp : OpTraits {
  static constexpr const char* kName = "project_points_bal";
  static constexpr const char* kArgs = "camera:9;X:3";
  static constexpr size_t kArity = 2;
  static constexpr bool kRodrigues = true;  // of camera[0:3]
  static constexpr bool kLanes = true;
  static std::vector<int64_t> out_tail(const int64_t*) { return {2}; }
  template <typename T> static void value(const Elem<T, 2>& e, T* out) { bal_value_with(e.k, e.in[0], e.in[1], out); }
  template <typename T> static void vjp(const Elem<T, 2>& e, const T* g, T* const* grads) {
    bal_vjp_with(e.k, e.in[0], e.in[1], g, grads[0], grads[1]);
  }
  template <typename T> static void jacobians(const Elem<T, 2>& e, T* out, T* const* jacs) {
    bal_jacobians_with(e.k, e.in[0], e.in[1], out, jacs[0], jacs[1]);
  }
};

}  // namespace imgeom
