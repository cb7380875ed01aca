// COLMAP's pinhole- and fisheye-kind camera models (torch_imgeom/cameras.py) as op structs for the
// kernel templates: project_<model>(params (P), X (3)) -> pixels (2), the Jacobians in params and
// X, and their vector-Jacobian product. The math is cameras.py's, piece for piece (the plane, the
// fisheye map, the distortion, f m + c), in the dtype's arithmetic as there; a point that fails
// COLMAP's depth test (Z >= eps) gets nan value and Jacobians, as on the torch path. FOV and the
// custom maps (division, EUCM, equirectangular) follow cameras.py's formulas too.
#pragma once

#include <cmath>
#include <limits>

#include "imgeom_lanes.h"

namespace imgeom {
namespace camera {

constexpr double kEps = 2.220446049250313e-16;  // COLMAP's thresholds: double's epsilon, every dtype

// (z / (1 + z^2) - atan z) / z^3 without cancellation, from atan_z = atan z: cameras.py's
// _atan_slope (14-term series below 0.2; both sides computed, selected lane by lane).
template <typename T>
inline T atan_slope(T z, T atan_z) {
  const T z2 = z * z;
  T s{};
  for (int k = 14; k >= 1; --k) s = s * z2 + lit<T>(((k % 2) ? -1.0 : 1.0) * 2.0 * k / (2.0 * k + 1.0));
  return lane_abs(z) < lit<T>(0.2) ? s : (z / (lit<T>(1) + z2) - atan_z) / (z2 * z);
}

// OpenCV's decentering of u with (p1, p2): value t, Jacobian Jt (2x2), columns for p1 and p2.
template <typename T>
inline void tangential(const T* u, T p1, T p2, T* t, T* Jt, T* Jp1, T* Jp2) {
  const T x = u[0], y = u[1], r2 = x * x + y * y, two = lit<T>(2), six = lit<T>(6);
  t[0] = two * p1 * x * y + p2 * (r2 + two * x * x);
  t[1] = two * p2 * x * y + p1 * (r2 + two * y * y);
  Jt[0] = two * p1 * y + six * p2 * x;
  Jt[1] = two * p1 * x + two * p2 * y;
  Jt[2] = two * p2 * y + two * p1 * x;
  Jt[3] = two * p2 * x + six * p1 * y;
  Jp1[0] = two * x * y;
  Jp1[1] = r2 + two * y * y;
  Jp2[0] = r2 + two * x * x;
  Jp2[1] = two * x * y;
}

// m = u s(r2) and its Jacobian s I + 2 s'(r2) u u^T, as cameras.py's _radial_scale forms them:
// s * 0 off the diagonal too, so that a non-finite s gives the torch path's nan (IEEE arithmetic,
// the same on both backends).
template <typename T>
inline void radial_scale(const T* u, T s, T ds, T* m, T* Ju) {
  const T two_ds = lit<T>(2) * ds;
  m[0] = u[0] * s;
  m[1] = u[1] * s;
  Ju[0] = s + two_ds * (u[0] * u[0]);
  Ju[1] = s * lit<T>(0) + two_ds * (u[0] * u[1]);
  Ju[2] = Ju[1];
  Ju[3] = s + two_ds * (u[1] * u[1]);
}

// u (1 + c_0 r2 + ... + c_{n-1} r2^n): value, Ju (2x2), and d/dc_i = u r2^(i+1) into Jk's columns
// cols[i] of a 2 x ldk matrix.
template <typename T>
inline void radial(const T* c, int n, const T* u, T* m, T* Ju, T* Jk, int ldk, const int* cols) {
  const T r2 = u[0] * u[0] + u[1] * u[1];
  T s = lit<T>(1), ds{}, power = lit<T>(1);
  for (int i = 0; i < n; ++i) {
    ds += lit<T>(i + 1) * c[i] * power;
    power *= r2;
    s += c[i] * power;
    Jk[cols[i]] = u[0] * power;
    Jk[ldk + cols[i]] = u[1] * power;
  }
  radial_scale(u, s, ds, m, Ju);
}

// The distortions: apply(k, u, m, Ju (2x2), Jk (2 x kExtra)); kLanes: written for lanes too (T a
// vector); zero(a, i): Jk[a][i] is a structural zero (0 for every input, non-finite ones too: the
// library's contract, checked by tests/test_contracts.py against both backends). The defaults:
struct Piece {
  static constexpr bool kLanes = true;
  static constexpr bool zero(int, int) { return false; }
  static constexpr bool zero_X(int, int) { return false; }  // the custom maps' J_X
  // Newton's start for the distortion's inverse (imgeom_unprojections.h): the distorted point.
  template <typename T>
  static void start(const T*, const T* target, T* plane) {
    plane[0] = target[0], plane[1] = target[1];
  }
};

struct NoDistortion : Piece {
  static constexpr int kExtra = 0;
  template <typename T>
  static void apply(const T*, const T* u, T* m, T* Ju, T*) {
    m[0] = u[0], m[1] = u[1];
    Ju[0] = lit<T>(1), Ju[1] = T{}, Ju[2] = T{}, Ju[3] = lit<T>(1);
  }
};

template <int K>
struct Radial : Piece {  // SIMPLE_RADIAL, RADIAL and their fisheye twins (K = 1, 2), OPENCV_FISHEYE (K = 4)
  static constexpr int kExtra = K;
  template <typename T>
  static void apply(const T* k, const T* u, T* m, T* Ju, T* Jk) {
    int cols[K];
    for (int i = 0; i < K; ++i) cols[i] = i;
    radial(k, K, u, m, Ju, Jk, K, cols);
  }
};

struct OpenCV : Piece {  // k1, k2, p1, p2
  static constexpr int kExtra = 4;
  template <typename T>
  static void apply(const T* k, const T* u, T* m, T* Ju, T* Jk) {
    const int cols[2] = {0, 1};
    radial(k, 2, u, m, Ju, Jk, 4, cols);
    T t[2], Jt[4], Jp1[2], Jp2[2];
    tangential(u, k[2], k[3], t, Jt, Jp1, Jp2);
    m[0] += t[0], m[1] += t[1];
    for (int i = 0; i < 4; ++i) Ju[i] += Jt[i];
    Jk[2] = Jp1[0], Jk[4 + 2] = Jp1[1], Jk[3] = Jp2[0], Jk[4 + 3] = Jp2[1];
  }
};

struct FullOpenCV : Piece {  // k1, k2, p1, p2, k3, k4, k5, k6: (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)
  static constexpr int kExtra = 8;
  template <typename T>
  static void apply(const T* k, const T* u, T* m, T* Ju, T* Jk) {
    const T one = lit<T>(1), two = lit<T>(2), three = lit<T>(3);
    const T r2 = u[0] * u[0] + u[1] * u[1], r4 = r2 * r2, r6 = r4 * r2;
    const T num = one + k[0] * r2 + k[1] * r4 + k[4] * r6, dnum = k[0] + two * k[1] * r2 + three * k[4] * r4;
    const T den = one + k[5] * r2 + k[6] * r4 + k[7] * r6, dden = k[5] + two * k[6] * r2 + three * k[7] * r4;
    const T s = num / den, ds = (dnum * den - num * dden) / (den * den);
    T t[2], Jt[4], Jp1[2], Jp2[2];
    tangential(u, k[2], k[3], t, Jt, Jp1, Jp2);
    m[0] = u[0] * s + t[0];
    m[1] = u[1] * s + t[1];
    Ju[0] = s + two * ds * u[0] * u[0] + Jt[0];
    Ju[1] = two * ds * u[0] * u[1] + Jt[1];
    Ju[2] = two * ds * u[0] * u[1] + Jt[2];
    Ju[3] = s + two * ds * u[1] * u[1] + Jt[3];
    const T powers[3] = {r2, r4, r6};
    const int num_cols[3] = {0, 1, 4}, den_cols[3] = {5, 6, 7};
    for (int a = 0; a < 2; ++a) {
      for (int i = 0; i < 3; ++i) {
        Jk[a * 8 + num_cols[i]] = u[a] * powers[i] / den;
        Jk[a * 8 + den_cols[i]] = -u[a] * s * powers[i] / den;
      }
      Jk[a * 8 + 2] = Jp1[a];
      Jk[a * 8 + 3] = Jp2[a];
    }
  }
};

struct ThinPrismFisheye : Piece {  // k1, k2, p1, p2, k3, k4, sx1, sy1
  static constexpr int kExtra = 8;
  static constexpr bool zero(int a, int i) { return (a == 1 && i == 6) || (a == 0 && i == 7); }
  template <typename T>
  static void apply(const T* k, const T* u, T* m, T* Ju, T* Jk) {
    const T c[4] = {k[0], k[1], k[4], k[5]};
    const int cols[4] = {0, 1, 4, 5};
    radial(c, 4, u, m, Ju, Jk, 8, cols);
    T t[2], Jt[4], Jp1[2], Jp2[2];
    tangential(u, k[2], k[3], t, Jt, Jp1, Jp2);
    const T r2 = u[0] * u[0] + u[1] * u[1], s[2] = {k[6], k[7]};
    for (int a = 0; a < 2; ++a) {
      m[a] += t[a] + s[a] * r2;
      for (int b = 0; b < 2; ++b) Ju[a * 2 + b] += Jt[a * 2 + b] + lit<T>(2) * s[a] * u[b];
      Jk[a * 8 + 2] = Jp1[a];
      Jk[a * 8 + 3] = Jp2[a];
      Jk[a * 8 + 6] = a == 0 ? r2 : T{};
      Jk[a * 8 + 7] = a == 1 ? r2 : T{};
    }
  }
};

struct RadTanThinPrismFisheye : Piece {  // k0..k5, p0, p1, s0..s3 (Aria's Fisheye624)
  static constexpr int kExtra = 12;
  static constexpr bool zero(int a, int i) { return (a == 1 && (i == 8 || i == 9)) || (a == 0 && (i == 10 || i == 11)); }
  template <typename T>
  static void apply(const T* k, const T* u, T* m, T* Ju, T* Jk) {
    T x[2], Jxu[4], Jxk[12];
    const int cols[6] = {0, 1, 2, 3, 4, 5};
    radial(k, 6, u, x, Jxu, Jxk, 6, cols);
    T t[2], Jt[4], Jtp1[2], Jtp0[2];  // OpenCV's (p1, p2) = (p1, p0) of this model
    tangential(x, k[7], k[6], t, Jt, Jtp1, Jtp0);
    const T r2 = x[0] * x[0] + x[1] * x[1], two = lit<T>(2);
    const T prism[2] = {k[8] * r2 + k[9] * r2 * r2, k[10] * r2 + k[11] * r2 * r2};
    const T slope[2] = {k[8] + two * k[9] * r2, k[10] + two * k[11] * r2};
    T Jmx[4];
    for (int a = 0; a < 2; ++a)
      for (int b = 0; b < 2; ++b) Jmx[a * 2 + b] = lit<T>(a == b ? 1 : 0) + Jt[a * 2 + b] + two * slope[a] * x[b];
    for (int a = 0; a < 2; ++a) {
      m[a] = x[a] + t[a] + prism[a];
      for (int b = 0; b < 2; ++b) Ju[a * 2 + b] = Jmx[a * 2] * Jxu[b] + Jmx[a * 2 + 1] * Jxu[2 + b];
      for (int i = 0; i < 6; ++i) Jk[a * 12 + i] = Jmx[a * 2] * Jxk[i] + Jmx[a * 2 + 1] * Jxk[6 + i];
      Jk[a * 12 + 6] = Jtp0[a];
      Jk[a * 12 + 7] = Jtp1[a];
      Jk[a * 12 + 8] = a == 0 ? r2 : T{};
      Jk[a * 12 + 9] = a == 0 ? r2 * r2 : T{};
      Jk[a * 12 + 10] = a == 1 ? r2 : T{};
      Jk[a * 12 + 11] = a == 1 ? r2 * r2 : T{};
    }
  }
};

// FOV's omega: m = u F(r2, omega), cameras.py's _fov_factor in its three branches (omega^2 < 1e-4,
// r2 < 1e-4, the closed form), computed in double for every dtype as there (dF/domega is a
// difference of O(1) terms) and rounded to T after. One element at a time (kLanes false: no
// vector tan).
struct Fov : Piece {
  static constexpr int kExtra = 1;
  static constexpr bool kLanes = false;
  static void factor(double r2, double omega, double* F, double* F_r2, double* F_w) {
    const double o2 = omega * omega;
    if (o2 < 1e-4) {
      *F = o2 * r2 / 3 - o2 / 12 + 1, *F_r2 = o2 / 3 + 0 * r2, *F_w = 2 * omega * (r2 / 3 - 1.0 / 12);
      return;
    }
    const double w = omega, t = std::tan(w / 2), dt = (1 + t * t) / 2, E = 1 + t * t - 2 * t / w;
    if (r2 < 1e-4) {
      *F = (6 * t - 8 * r2 * t * t * t) / (3 * w);
      *F_r2 = -8 * (t * t * t) / (3 * w) + 0 * r2;
      *F_w = (3 * E - r2 * t * t * (24 * dt - 8 * t / w)) / (3 * w);
      return;
    }
    const double rs = std::sqrt(r2), q = 1 + 4 * rs * rs * t * t, z = 2 * rs * t, at = std::atan(z);
    const double h = atan_slope(z, at);
    *F = at / (rs * w);
    *F_r2 = 4 * (t * t * t) * h / w;
    *F_w = (E / q + (2 * t / w) * z * z * h) / w;
  }
  // Newton's start: the closed-form inverse, target tan(r omega) / (2 r tan(omega / 2)), where it
  // exists (omega^2 >= 1e-4, 0 < r omega < pi / 2), in double; else the target (cameras.py's
  // _fov_start).
  template <typename T>
  static void start(const T* k, const T* target, T* plane) {
    constexpr double kHalfPi = 1.57079632679489661923;
    const double w = static_cast<double>(k[0]), x = static_cast<double>(target[0]), y = static_cast<double>(target[1]);
    const double r = std::sqrt(x * x + y * y), rw = r * w;
    const double factor = (w * w >= 1e-4 && rw > 0 && rw < kHalfPi) ? std::tan(rw) / (2 * r * std::tan(w / 2)) : 1.0;
    plane[0] = target[0] * static_cast<T>(factor), plane[1] = target[1] * static_cast<T>(factor);
  }
  template <typename T>
  static void apply(const T* k, const T* u, T* m, T* Ju, T* Jk) {
    double F, F_r2, F_w;
    factor(static_cast<double>(u[0] * u[0] + u[1] * u[1]), static_cast<double>(k[0]), &F, &F_r2, &F_w);
    radial_scale(u, static_cast<T>(F), static_cast<T>(F_r2), m, Ju);
    const T sw = static_cast<T>(F_w);
    Jk[0] = u[0] * sw, Jk[1] = u[1] * sw;
  }
};

// The custom maps of the camera point (cameras.py's _division_map, _eucm_map,
// _equirectangular_map): apply(k, X, m, JX (2x3), Jk (2 x kExtra)) returns where the point
// projects (a bool or a lane mask); zero and zero_X name the structural zeros of Jk and JX.
struct Division : Piece {  // k: m = r (X, Y), r = 2 / (Z + sqrt(Z^2 - 4 k rho^2)); no depth test (COLMAP's)
  static constexpr int kExtra = 1;
  template <typename T>
  static auto apply(const T* k, const T* X, T* m, T* JX, T* Jk) {
    const T rho2 = X[0] * X[0] + X[1] * X[1], disc2 = X[2] * X[2] - lit<T>(4) * rho2 * k[0];
    const auto valid = disc2 >= T{};
    const T D = lane_sqrt(valid ? disc2 : lit<T>(1)), s = X[2] + D, r = lit<T>(2) / s, dr_ds = -r / s;
    const T dr[3] = {dr_ds * (-lit<T>(4) * k[0] * X[0] / D), dr_ds * (-lit<T>(4) * k[0] * X[1] / D),
                     dr_ds * (lit<T>(1) + X[2] / D)};
    for (int a = 0; a < 2; ++a) {
      m[a] = X[a] * r;
      for (int b = 0; b < 3; ++b) JX[a * 3 + b] = r * lit<T>(a == b ? 1 : 0) + X[a] * dr[b];
      Jk[a] = X[a] * dr_ds * (-lit<T>(2) * rho2 / D);
    }
    return valid;
  }
  // The z = 1 point of the normalized pixel ud: ud / (1 + k |ud|^2) (COLMAP's closed form).
  template <typename T>
  static void unproject(const T* k, const T* ud, T* U) {
    const T scale = T(1) + k[0] * (ud[0] * ud[0] + ud[1] * ud[1]);
    U[0] = ud[0] / scale, U[1] = ud[1] / scale, U[2] = T(1);
  }
};

struct Eucm : Piece {  // alpha, beta: m = (X, Y) / (alpha rho + (1 - alpha) Z), rho = sqrt(beta (X^2 + Y^2) + Z^2)
  static constexpr int kExtra = 2;
  template <typename T>
  static auto apply(const T* k, const T* X, T* m, T* JX, T* Jk) {
    const T alpha = k[0], beta = k[1], one = lit<T>(1), xy2 = X[0] * X[0] + X[1] * X[1];
    const T rho2 = beta * xy2 + X[2] * X[2];
    const auto real = rho2 >= T{};
    const T rho = lane_sqrt(real ? rho2 : one), den = alpha * rho + (one - alpha) * X[2];
    const auto valid = (X[2] >= lit<T>(kEps)) & real & (den >= lit<T>(kEps));
    const T dden[3] = {alpha * beta * X[0] / rho, alpha * beta * X[1] / rho, alpha * X[2] / rho + (one - alpha)};
    const T dden_dk[2] = {rho - X[2], alpha * xy2 / (lit<T>(2) * rho)};
    for (int a = 0; a < 2; ++a) {
      m[a] = X[a] / den;
      const T scaled = m[a] / den;
      for (int b = 0; b < 3; ++b) JX[a * 3 + b] = lit<T>(a == b ? 1 : 0) / den - scaled * dden[b];
      for (int i = 0; i < 2; ++i) Jk[a * 2 + i] = -(scaled * dden_dk[i]);
    }
    return valid;
  }
  // COLMAP's closed-form inverse (cameras.py's _eucm_unproject): nan where it has none.
  template <typename T>
  static void unproject(const T* k, const T* ud, T* U) {
    const T alpha = k[0], beta = k[1], one = T(1), r2 = ud[0] * ud[0] + ud[1] * ud[1], gamma = one - alpha;
    const T radicand = one - (alpha - gamma) * beta * r2, root = std::sqrt(radicand >= T{} ? radicand : one);
    const T helper_den = alpha * root + gamma, helper = (one - alpha * alpha * beta * r2) / helper_den;
    const bool ok = radicand >= T{} && helper_den >= T(kEps) && helper >= T(kEps);
    const T nan = T(std::numeric_limits<double>::quiet_NaN());
    U[0] = ok ? ud[0] / helper : nan, U[1] = ok ? ud[1] / helper : nan, U[2] = ok ? one : nan;
  }
};

struct Equirectangular : Piece {  // W, H: x = (atan2(X, Z) / 2 pi + 1/2) W, y = (1/2 - atan2(-Y, |(X, Z)|) / pi) H
  static constexpr int kExtra = 2;
  static constexpr bool zero(int a, int i) { return a != i; }  // x on W only, y on H only
  static constexpr bool zero_X(int a, int b) { return a == 0 && b == 1; }  // x does not see Y
  template <typename T>
  static auto apply(const T* k, const T* X, T* m, T* JX, T* Jk) {
    constexpr double kPi = 3.14159265358979323846;
    const T W = k[0], H = k[1], x = X[0], y = X[1], z = X[2];
    const T h2 = x * x + z * z, h = lane_sqrt(h2), q = h2 + y * y, half = lit<T>(0.5);
    const auto valid = h + lane_abs(y) >= lit<T>(kEps);
    const T a = lane_atan2(x, z) / lit<T>(2 * kPi) + half, b = half - lane_atan2(-y, h) / lit<T>(kPi);
    const T dtheta[3] = {z / h2, T{}, -x / h2};
    const T dphi[3] = {y * x / (h * q), -h / q, y * z / (h * q)};
    m[0] = a * W, m[1] = b * H;
    for (int c = 0; c < 3; ++c) {
      JX[c] = W * dtheta[c] / lit<T>(2 * kPi);
      JX[3 + c] = -H * dphi[c] / lit<T>(kPi);
    }
    Jk[0] = a, Jk[1] = T{}, Jk[2] = T{}, Jk[3] = b;
    return valid;
  }
  // The ray's z = 1 point (cameras.py's _equirectangular_ray): theta = 2 pi (x / W - 1/2),
  // phi = pi (1/2 - y / H); nan where the ray has z <= eps.
  template <typename T>
  static void unproject(const T* k, const T* x, T* U) {
    constexpr double kPi = 3.14159265358979323846;
    const T theta = T(2 * kPi) * (x[0] / k[0] - T(0.5)), phi = T(kPi) * (T(0.5) - x[1] / k[1]);
    const T z = std::cos(phi) * std::cos(theta);
    const bool ok = z > T(kEps);
    const T nan = T(std::numeric_limits<double>::quiet_NaN());
    U[0] = ok ? std::cos(phi) * std::sin(theta) / z : nan;
    U[1] = ok ? -std::sin(phi) / z : nan;
    U[2] = ok ? T(1) : nan;
  }
};

// x = f m + c of a custom map (Focal 0: x = m), its Jacobians (null: not wanted); nan where the
// map has no projection, the structural zeros (focal lengths, principal point) 0 always.
template <int Focal, class Map>
struct CustomProjection {
  static constexpr int kOffset = Focal ? Focal + 2 : 0;
  static constexpr int kP = kOffset + Map::kExtra;
  static constexpr bool kLanes = Map::kLanes;
  static constexpr bool zero_params(int a, int i) {
    return i >= kOffset ? Map::zero(a, i - kOffset) : ((Focal == 2 && i < 2 && i != a) || (i == Focal + 1 - a));
  }
  static constexpr bool zero_X(int a, int b) { return Map::zero_X(a, b); }

  template <typename T>
  static void compute(const T* p, const T* X, T* x_out, T* Jp_out, T* JX_out) {
    T m[2], JmX[6], Jk[2 * Map::kExtra];
    const auto valid = Map::apply(p + kOffset, X, m, JmX, Jk);
    const T nan = lit<T>(std::numeric_limits<double>::quiet_NaN()), one = lit<T>(1);
    const T f[2] = {Focal ? p[0] : one, Focal == 2 ? p[1] : (Focal ? p[0] : one)};
    const T c[2] = {Focal ? p[Focal] : T{}, Focal ? p[Focal + 1] : T{}};
    for (int a = 0; a < 2; ++a) x_out[a] = valid ? f[a] * m[a] + c[a] : nan;
    if (JX_out)
      for (int i = 0; i < 6; ++i) JX_out[i] = zero_X(i / 3, i % 3) ? T{} : (valid ? f[i / 3] * JmX[i] : nan);
    if (Jp_out) {
      for (int a = 0; a < 2; ++a) {
        T* row = Jp_out + a * kP;
        for (int i = 0; i < kOffset; ++i) row[i] = T{};
        if constexpr (Focal > 0) {
          row[Focal == 1 ? 0 : a] = valid ? m[a] : nan;
          row[Focal + a] = valid ? one : nan;
        }
        for (int i = 0; i < Map::kExtra; ++i)
          row[kOffset + i] = Map::zero(a, i) ? T{}
                             : valid        ? (Focal ? f[a] * Jk[a * Map::kExtra + i] : Jk[a * Map::kExtra + i])
                                            : nan;
      }
    }
  }
};

// x = f m + c of a pinhole or fisheye plane, its Jacobians (Jp: 2 x P, JX: 2 x 3; null: not wanted).
// Written for lanes (T a vector, imgeom_lanes.h): COLMAP's depth test and the fisheye map's
// branches are selections, lane by lane; a lane that fails the depth test gets nan.
template <int Focal, bool Fisheye, class D>
struct Projection {
  static constexpr int kP = Focal + 2 + D::kExtra;
  static constexpr bool kLanes = D::kLanes;
  // The structural zeros of J_params (2 x P) and J_X (2 x 3), as cameras.py's _structural_zeros.
  static constexpr bool zero_params(int a, int i) {
    return (Focal == 2 && i < 2 && i != a) || (i == Focal + 1 - a) || (i >= Focal + 2 && D::zero(a, i - Focal - 2));
  }
  static constexpr bool kPlain = !Fisheye && D::kExtra == 0;  // u itself: x on (X, Z), y on (Y, Z)
  static constexpr bool zero_X(int a, int b) { return kPlain && b < 2 && a != b; }

  template <typename T>
  static void compute(const T* p, const T* X, T* x_out, T* Jp_out, T* JX_out) {
    const auto valid = X[2] >= lit<T>(kEps);  // COLMAP's depth test: false for nan too
    const T nan = lit<T>(std::numeric_limits<double>::quiet_NaN());
    const T one = lit<T>(1), iz = one / X[2];
    T u[2] = {X[0] * iz, X[1] * iz};
    T J[6] = {iz, T{}, -u[0] * iz, T{}, iz, -u[1] * iz};  // d u / d X
    if constexpr (Fisheye) {  // cameras.py's _fisheye_plane
      const T r2 = u[0] * u[0] + u[1] * u[1];
      const auto big = r2 > lit<T>(kEps * kEps);
      const T r = lane_sqrt(big ? r2 : one), at = lane_atan(r);
      const T series = one - r2 / lit<T>(3) + r2 * r2 / lit<T>(5) - r2 * r2 * r2 / lit<T>(7);
      const T g = r2 < lit<T>(1e-4) ? series : (big ? at / r : one);
      const T slope = big ? atan_slope(r, at) : T{};
      const T F[4] = {g + slope * u[0] * u[0], slope * u[0] * u[1], slope * u[0] * u[1], g + slope * u[1] * u[1]};
      T JF[6];
      for (int a = 0; a < 2; ++a)
        for (int b = 0; b < 3; ++b) JF[a * 3 + b] = F[a * 2] * J[b] + F[a * 2 + 1] * J[3 + b];
      u[0] *= g, u[1] *= g;
      for (int i = 0; i < 6; ++i) J[i] = JF[i];
    }
    T m[2], Ju[4], Jk[2 * (D::kExtra > 0 ? D::kExtra : 1)];
    D::apply(p + Focal + 2, u, m, Ju, Jk);
    const T f[2] = {p[0], Focal == 2 ? p[1] : p[0]};
    const T c[2] = {p[Focal], p[Focal + 1]};
    x_out[0] = valid ? f[0] * m[0] + c[0] : nan;
    x_out[1] = valid ? f[1] * m[1] + c[1] : nan;
    if (JX_out)
      for (int a = 0; a < 2; ++a)
        for (int b = 0; b < 3; ++b) {
          const T chained = D::kExtra == 0 ? J[a * 3 + b] : Ju[a * 2] * J[b] + Ju[a * 2 + 1] * J[3 + b];
          JX_out[a * 3 + b] = zero_X(a, b) ? T{} : (valid ? f[a] * chained : nan);
        }
    if (Jp_out) {
      for (int a = 0; a < 2; ++a) {
        T* row = Jp_out + a * kP;
        for (int i = 0; i < kP; ++i) row[i] = T{};
        if (Focal == 1) {
          row[0] = valid ? m[a] : nan;
        } else {
          row[a] = valid ? m[a] : nan;
        }
        row[Focal + a] = valid ? one : nan;
        for (int i = 0; i < D::kExtra; ++i)
          if (!D::zero(a, i)) row[Focal + 2 + i] = valid ? f[a] * Jk[a * D::kExtra + i] : nan;
      }
    }
  }
};

}  // namespace camera
}  // namespace imgeom
