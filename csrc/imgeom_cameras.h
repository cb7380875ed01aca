// COLMAP's pinhole- and fisheye-kind camera models (torch_imgeom/cameras.py) as op structs for the
// kernel templates: project_<model>(params (P), X (3)) -> pixels (2), the Jacobians in params and
// X, and their vector-Jacobian product. The math is cameras.py's, piece for piece (the plane, the
// fisheye map, the distortion, f m + c), in the dtype's arithmetic as there; a point that fails
// COLMAP's depth test (Z >= eps) gets nan value and Jacobians, as on the torch path. FOV and the
// custom maps (division, EUCM, equirectangular) have no C++ kernel (the torch path runs them).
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

// u (1 + c_0 r2 + ... + c_{n-1} r2^n): value, Ju (2x2), and d/dc_i = u r2^(i+1) into Jk's columns
// cols[i] of a 2 x ldk matrix.
template <typename T>
inline void radial(const T* c, int n, const T* u, T* m, T* Ju, T* Jk, int ldk, const int* cols) {
  const T r2 = u[0] * u[0] + u[1] * u[1], two = lit<T>(2);
  T s = lit<T>(1), ds{}, power = lit<T>(1);
  for (int i = 0; i < n; ++i) {
    ds += lit<T>(i + 1) * c[i] * power;
    power *= r2;
    s += c[i] * power;
    Jk[cols[i]] = u[0] * power;
    Jk[ldk + cols[i]] = u[1] * power;
  }
  m[0] = u[0] * s;
  m[1] = u[1] * s;
  // s I + 2 s' u u^T as cameras.py forms it: s * 0 off the diagonal too, so that a non-finite s
  // gives the torch path's nan (IEEE arithmetic, the same on both backends)
  Ju[0] = s + two * ds * u[0] * u[0];
  Ju[1] = s * lit<T>(0) + two * ds * u[0] * u[1];
  Ju[2] = Ju[1];
  Ju[3] = s + two * ds * u[1] * u[1];
}

// The distortions: apply(k, u, m, Ju (2x2), Jk (2 x kExtra)); zero(a, i): Jk[a][i] is a structural
// zero (0 for every input, non-finite ones too: the library's contract, checked by
// tests/test_contracts.py against both backends).
struct NoDistortion {
  static constexpr int kExtra = 0;
  static constexpr bool zero(int, int) { return false; }
  template <typename T>
  static void apply(const T*, const T* u, T* m, T* Ju, T*) {
    m[0] = u[0], m[1] = u[1];
    Ju[0] = lit<T>(1), Ju[1] = T{}, Ju[2] = T{}, Ju[3] = lit<T>(1);
  }
};

template <int K>
struct Radial {  // SIMPLE_RADIAL, RADIAL and their fisheye twins (K = 1, 2), OPENCV_FISHEYE (K = 4)
  static constexpr int kExtra = K;
  static constexpr bool zero(int, int) { return false; }
  template <typename T>
  static void apply(const T* k, const T* u, T* m, T* Ju, T* Jk) {
    int cols[K];
    for (int i = 0; i < K; ++i) cols[i] = i;
    radial(k, K, u, m, Ju, Jk, K, cols);
  }
};

struct OpenCV {  // k1, k2, p1, p2
  static constexpr int kExtra = 4;
  static constexpr bool zero(int, int) { return false; }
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

struct FullOpenCV {  // k1, k2, p1, p2, k3, k4, k5, k6: (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)
  static constexpr int kExtra = 8;
  static constexpr bool zero(int, int) { return false; }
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

struct ThinPrismFisheye {  // k1, k2, p1, p2, k3, k4, sx1, sy1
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

struct RadTanThinPrismFisheye {  // k0..k5, p0, p1, s0..s3 (Aria's Fisheye624)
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

// x = f m + c of a pinhole or fisheye plane, its Jacobians (Jp: 2 x P, JX: 2 x 3; null: not wanted).
// Written for lanes (T a vector, imgeom_lanes.h): COLMAP's depth test and the fisheye map's
// branches are selections, lane by lane; a lane that fails the depth test gets nan.
template <int Focal, bool Fisheye, class D>
struct Projection {
  static constexpr int kP = Focal + 2 + D::kExtra;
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

// The op struct of one model: kName and kArgs from the IMGEOM_CAMERA_OP line below.
template <class Proj>
struct CameraProjectOp : OpTraits {
  static constexpr size_t kArity = 2;
  static constexpr bool kLanes = true;
  static constexpr int kP = Proj::kP;
  static std::vector<int64_t> out_tail(const int64_t*) { return {2}; }
  template <typename T> static void value(const Elem<T, 2>& e, T* out) {
    Proj::compute(e.in[0], e.in[1], out, static_cast<T*>(nullptr), static_cast<T*>(nullptr));
  }
  template <typename T> static void vjp(const Elem<T, 2>& e, const T* g, T* const* grads) {
    T x[2], Jp[2 * kP], JX[6];
    Proj::compute(e.in[0], e.in[1], x, Jp, JX);
    for (int i = 0; i < kP; ++i) grads[0][i] = g[0] * Jp[i] + g[1] * Jp[kP + i];
    for (int i = 0; i < 3; ++i) grads[1][i] = g[0] * JX[i] + g[1] * JX[3 + i];
  }
  template <typename T> static void jacobians(const Elem<T, 2>& e, T* out, T* const* jacs) {
    Proj::compute(e.in[0], e.in[1], out, jacs[0], jacs[1]);
  }
};

// One model: its struct, its name and parameter count (cameras.py's declaration, checked by the
// signature test against Python's).
#define IMGEOM_CAMERA_OP(Struct, name, P, Focal, Fisheye, Distortion)                             \
  struct Struct : CameraProjectOp<camera::Projection<Focal, Fisheye, camera::Distortion>> {        \
    static_assert(camera::Projection<Focal, Fisheye, camera::Distortion>::kP == P, #Struct " P"); \
    static constexpr const char* kName = "project_" name;                                        \
    static constexpr const char* kArgs = "params:" #P ";X:3";                                    \
  };

IMGEOM_CAMERA_OP(ProjectSimplePinholeOp, "simple_pinhole", 3, 1, false, NoDistortion)
IMGEOM_CAMERA_OP(ProjectPinholeOp, "pinhole", 4, 2, false, NoDistortion)
IMGEOM_CAMERA_OP(ProjectSimpleRadialOp, "simple_radial", 4, 1, false, Radial<1>)
IMGEOM_CAMERA_OP(ProjectRadialOp, "radial", 5, 1, false, Radial<2>)
IMGEOM_CAMERA_OP(ProjectOpencvOp, "opencv", 8, 2, false, OpenCV)
IMGEOM_CAMERA_OP(ProjectOpencvFisheyeOp, "opencv_fisheye", 8, 2, true, Radial<4>)
IMGEOM_CAMERA_OP(ProjectFullOpencvOp, "full_opencv", 12, 2, false, FullOpenCV)
IMGEOM_CAMERA_OP(ProjectSimpleRadialFisheyeOp, "simple_radial_fisheye", 4, 1, true, Radial<1>)
IMGEOM_CAMERA_OP(ProjectRadialFisheyeOp, "radial_fisheye", 5, 1, true, Radial<2>)
IMGEOM_CAMERA_OP(ProjectThinPrismFisheyeOp, "thin_prism_fisheye", 12, 2, true, ThinPrismFisheye)
IMGEOM_CAMERA_OP(ProjectRadTanThinPrismFisheyeOp, "rad_tan_thin_prism_fisheye", 16, 2, true, RadTanThinPrismFisheye)
IMGEOM_CAMERA_OP(ProjectSimpleFisheyeOp, "simple_fisheye", 3, 1, true, NoDistortion)
IMGEOM_CAMERA_OP(ProjectFisheyeOp, "fisheye", 4, 2, true, NoDistortion)

}  // namespace imgeom

// clang-format off
// The camera ops with C++ kernels (compiled in imgeom_camera_kernels.cpp); cameras.CPP_MODELS
// names the same models on the Python side (a test checks the two agree).
#define IMGEOM_CAMERA_OPS(X)                     \
  X(::imgeom::ProjectSimplePinholeOp)            \
  X(::imgeom::ProjectPinholeOp)                  \
  X(::imgeom::ProjectSimpleRadialOp)             \
  X(::imgeom::ProjectRadialOp)                   \
  X(::imgeom::ProjectOpencvOp)                   \
  X(::imgeom::ProjectOpencvFisheyeOp)            \
  X(::imgeom::ProjectFullOpencvOp)               \
  X(::imgeom::ProjectSimpleRadialFisheyeOp)      \
  X(::imgeom::ProjectRadialFisheyeOp)            \
  X(::imgeom::ProjectThinPrismFisheyeOp)         \
  X(::imgeom::ProjectRadTanThinPrismFisheyeOp)   \
  X(::imgeom::ProjectSimpleFisheyeOp)            \
  X(::imgeom::ProjectFisheyeOp)
// clang-format on
