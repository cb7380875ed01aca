// COLMAP's pinhole- and fisheye-kind camera models (torch_imgeom/cameras.py) as op structs for the
// kernel templates: project_<model>(params (P), X (3)) -> pixels (2), the Jacobians in params and
// X, and their vector-Jacobian product. The math is cameras.py's, piece for piece (the plane, the
// fisheye map, the distortion, f m + c), computed in double for float32 too; a point that fails
// COLMAP's depth test (Z >= eps) gets nan value and Jacobians, as on the torch path. FOV and the
// custom maps (division, EUCM, equirectangular) have no C++ kernel (the torch path runs them).
#pragma once

#include <cmath>
#include <limits>

namespace imgeom {
namespace camera {

using A = double;  // the arithmetic of every camera kernel
constexpr A kEps = 2.220446049250313e-16;  // COLMAP's thresholds: double's epsilon, every dtype

// (z / (1 + z^2) - atan z) / z^3 without cancellation: cameras.py's _atan_slope (14-term series below 0.2).
inline A atan_slope(A z) {
  if (std::fabs(z) < 0.2) {
    const A z2 = z * z;
    A s = 0;
    for (int k = 14; k >= 1; --k) s = s * z2 + ((k % 2) ? -1.0 : 1.0) * 2.0 * k / (2.0 * k + 1.0);
    return s;
  }
  return (z / (1 + z * z) - std::atan(z)) / (z * z * z);
}

// OpenCV's decentering of u with (p1, p2): value t, Jacobian Jt (2x2), columns for p1 and p2.
inline void tangential(const A* u, A p1, A p2, A* t, A* Jt, A* Jp1, A* Jp2) {
  const A x = u[0], y = u[1], r2 = x * x + y * y;
  t[0] = 2 * p1 * x * y + p2 * (r2 + 2 * x * x);
  t[1] = 2 * p2 * x * y + p1 * (r2 + 2 * y * y);
  Jt[0] = 2 * p1 * y + 6 * p2 * x;
  Jt[1] = 2 * p1 * x + 2 * p2 * y;
  Jt[2] = 2 * p2 * y + 2 * p1 * x;
  Jt[3] = 2 * p2 * x + 6 * p1 * y;
  Jp1[0] = 2 * x * y;
  Jp1[1] = r2 + 2 * y * y;
  Jp2[0] = r2 + 2 * x * x;
  Jp2[1] = 2 * x * y;
}

// u (1 + c_0 r2 + ... + c_{n-1} r2^n): value, Ju (2x2), and d/dc_i = u r2^(i+1) into Jk's columns
// cols[i] of a 2 x ldk matrix.
inline void radial(const A* c, int n, const A* u, A* m, A* Ju, A* Jk, int ldk, const int* cols) {
  const A r2 = u[0] * u[0] + u[1] * u[1];
  A s = 1, ds = 0, power = 1;
  for (int i = 0; i < n; ++i) {
    ds += (i + 1) * c[i] * power;
    power *= r2;
    s += c[i] * power;
    Jk[cols[i]] = u[0] * power;
    Jk[ldk + cols[i]] = u[1] * power;
  }
  m[0] = u[0] * s;
  m[1] = u[1] * s;
  // s I + 2 s' u u^T as cameras.py forms it: s * 0 off the diagonal too, so that a non-finite s
  // gives the torch path's nan (IEEE arithmetic, the same on both backends)
  Ju[0] = s + 2 * ds * u[0] * u[0];
  Ju[1] = s * 0.0 + 2 * ds * u[0] * u[1];
  Ju[2] = Ju[1];
  Ju[3] = s + 2 * ds * u[1] * u[1];
}

// The distortions: apply(k, u, m, Ju (2x2), Jk (2 x kExtra)); zero(a, i): Jk[a][i] is a structural
// zero (0 for every input, non-finite ones too: the library's contract, checked by
// tests/test_contracts.py against both backends).
struct NoDistortion {
  static constexpr int kExtra = 0;
  static constexpr bool zero(int, int) { return false; }
  static void apply(const A*, const A* u, A* m, A* Ju, A*) {
    m[0] = u[0], m[1] = u[1];
    Ju[0] = 1, Ju[1] = 0, Ju[2] = 0, Ju[3] = 1;
  }
};

template <int K>
struct Radial {  // SIMPLE_RADIAL, RADIAL and their fisheye twins (K = 1, 2), OPENCV_FISHEYE (K = 4)
  static constexpr int kExtra = K;
  static constexpr bool zero(int, int) { return false; }
  static void apply(const A* k, const A* u, A* m, A* Ju, A* Jk) {
    int cols[K];
    for (int i = 0; i < K; ++i) cols[i] = i;
    radial(k, K, u, m, Ju, Jk, K, cols);
  }
};

struct OpenCV {  // k1, k2, p1, p2
  static constexpr int kExtra = 4;
  static constexpr bool zero(int, int) { return false; }
  static void apply(const A* k, const A* u, A* m, A* Ju, A* Jk) {
    const int cols[2] = {0, 1};
    radial(k, 2, u, m, Ju, Jk, 4, cols);
    A t[2], Jt[4], Jp1[2], Jp2[2];
    tangential(u, k[2], k[3], t, Jt, Jp1, Jp2);
    m[0] += t[0], m[1] += t[1];
    for (int i = 0; i < 4; ++i) Ju[i] += Jt[i];
    Jk[2] = Jp1[0], Jk[4 + 2] = Jp1[1], Jk[3] = Jp2[0], Jk[4 + 3] = Jp2[1];
  }
};

struct FullOpenCV {  // k1, k2, p1, p2, k3, k4, k5, k6: (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)
  static constexpr int kExtra = 8;
  static constexpr bool zero(int, int) { return false; }
  static void apply(const A* k, const A* u, A* m, A* Ju, A* Jk) {
    const A r2 = u[0] * u[0] + u[1] * u[1], r4 = r2 * r2, r6 = r4 * r2;
    const A num = 1 + k[0] * r2 + k[1] * r4 + k[4] * r6, dnum = k[0] + 2 * k[1] * r2 + 3 * k[4] * r4;
    const A den = 1 + k[5] * r2 + k[6] * r4 + k[7] * r6, dden = k[5] + 2 * k[6] * r2 + 3 * k[7] * r4;
    const A s = num / den, ds = (dnum * den - num * dden) / (den * den);
    A t[2], Jt[4], Jp1[2], Jp2[2];
    tangential(u, k[2], k[3], t, Jt, Jp1, Jp2);
    m[0] = u[0] * s + t[0];
    m[1] = u[1] * s + t[1];
    Ju[0] = s + 2 * ds * u[0] * u[0] + Jt[0];
    Ju[1] = 2 * ds * u[0] * u[1] + Jt[1];
    Ju[2] = 2 * ds * u[0] * u[1] + Jt[2];
    Ju[3] = s + 2 * ds * u[1] * u[1] + Jt[3];
    const A powers[3] = {r2, r4, r6};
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
  static void apply(const A* k, const A* u, A* m, A* Ju, A* Jk) {
    const A c[4] = {k[0], k[1], k[4], k[5]};
    const int cols[4] = {0, 1, 4, 5};
    radial(c, 4, u, m, Ju, Jk, 8, cols);
    A t[2], Jt[4], Jp1[2], Jp2[2];
    tangential(u, k[2], k[3], t, Jt, Jp1, Jp2);
    const A r2 = u[0] * u[0] + u[1] * u[1], s[2] = {k[6], k[7]};
    for (int a = 0; a < 2; ++a) {
      m[a] += t[a] + s[a] * r2;
      for (int b = 0; b < 2; ++b) Ju[a * 2 + b] += Jt[a * 2 + b] + 2 * s[a] * u[b];
      Jk[a * 8 + 2] = Jp1[a];
      Jk[a * 8 + 3] = Jp2[a];
      Jk[a * 8 + 6] = a == 0 ? r2 : 0;
      Jk[a * 8 + 7] = a == 1 ? r2 : 0;
    }
  }
};

struct RadTanThinPrismFisheye {  // k0..k5, p0, p1, s0..s3 (Aria's Fisheye624)
  static constexpr int kExtra = 12;
  static constexpr bool zero(int a, int i) { return (a == 1 && (i == 8 || i == 9)) || (a == 0 && (i == 10 || i == 11)); }
  static void apply(const A* k, const A* u, A* m, A* Ju, A* Jk) {
    A x[2], Jxu[4], Jxk[12];
    const int cols[6] = {0, 1, 2, 3, 4, 5};
    radial(k, 6, u, x, Jxu, Jxk, 6, cols);
    A t[2], Jt[4], Jtp1[2], Jtp0[2];  // OpenCV's (p1, p2) = (p1, p0) of this model
    tangential(x, k[7], k[6], t, Jt, Jtp1, Jtp0);
    const A r2 = x[0] * x[0] + x[1] * x[1];
    const A prism[2] = {k[8] * r2 + k[9] * r2 * r2, k[10] * r2 + k[11] * r2 * r2};
    const A slope[2] = {k[8] + 2 * k[9] * r2, k[10] + 2 * k[11] * r2};
    A Jmx[4];
    for (int a = 0; a < 2; ++a)
      for (int b = 0; b < 2; ++b) Jmx[a * 2 + b] = (a == b ? 1 : 0) + Jt[a * 2 + b] + 2 * slope[a] * x[b];
    for (int a = 0; a < 2; ++a) {
      m[a] = x[a] + t[a] + prism[a];
      for (int b = 0; b < 2; ++b) Ju[a * 2 + b] = Jmx[a * 2] * Jxu[b] + Jmx[a * 2 + 1] * Jxu[2 + b];
      for (int i = 0; i < 6; ++i) Jk[a * 12 + i] = Jmx[a * 2] * Jxk[i] + Jmx[a * 2 + 1] * Jxk[6 + i];
      Jk[a * 12 + 6] = Jtp0[a];
      Jk[a * 12 + 7] = Jtp1[a];
      Jk[a * 12 + 8] = a == 0 ? r2 : 0;
      Jk[a * 12 + 9] = a == 0 ? r2 * r2 : 0;
      Jk[a * 12 + 10] = a == 1 ? r2 : 0;
      Jk[a * 12 + 11] = a == 1 ? r2 * r2 : 0;
    }
  }
};

// x = f m + c of a pinhole or fisheye plane, its Jacobians (Jp: 2 x P, JX: 2 x 3; null: not wanted).
// Returns false (and nan everywhere) where COLMAP's depth test fails.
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
  static void compute(const T* params_in, const T* X_in, T* x_out, T* Jp_out, T* JX_out) {
    A p[kP], X[3];
    for (int i = 0; i < kP; ++i) p[i] = static_cast<A>(params_in[i]);
    for (int i = 0; i < 3; ++i) X[i] = static_cast<A>(X_in[i]);
    if (!(X[2] >= kEps)) {
      const T nan = std::numeric_limits<T>::quiet_NaN();
      x_out[0] = x_out[1] = nan;
      if (Jp_out)
        for (int i = 0; i < 2 * kP; ++i) Jp_out[i] = zero_params(i / kP, i % kP) ? T(0) : nan;
      if (JX_out)
        for (int i = 0; i < 6; ++i) JX_out[i] = zero_X(i / 3, i % 3) ? T(0) : nan;
      return;
    }
    const A iz = 1 / X[2];
    A u[2] = {X[0] * iz, X[1] * iz};
    A J[6] = {iz, 0, -u[0] * iz, 0, iz, -u[1] * iz};  // d u / d X
    if (Fisheye) {  // cameras.py's _fisheye_plane
      const A r2 = u[0] * u[0] + u[1] * u[1];
      const bool big = r2 > kEps * kEps;
      const A r = std::sqrt(big ? r2 : 1.0);
      const A g = r2 < 1e-4 ? 1 - r2 / 3 + r2 * r2 / 5 - r2 * r2 * r2 / 7 : (big ? std::atan(r) / r : 1.0);
      const A slope = big ? atan_slope(r) : 0.0;
      const A F[4] = {g + slope * u[0] * u[0], slope * u[0] * u[1], slope * u[0] * u[1], g + slope * u[1] * u[1]};
      A JF[6];
      for (int a = 0; a < 2; ++a)
        for (int b = 0; b < 3; ++b) JF[a * 3 + b] = F[a * 2] * J[b] + F[a * 2 + 1] * J[3 + b];
      u[0] *= g, u[1] *= g;
      for (int i = 0; i < 6; ++i) J[i] = JF[i];
    }
    A m[2], Ju[4], Jk[2 * (D::kExtra > 0 ? D::kExtra : 1)];
    D::apply(p + Focal + 2, u, m, Ju, Jk);
    const A f[2] = {p[0], Focal == 2 ? p[1] : p[0]};
    const A c[2] = {p[Focal], p[Focal + 1]};
    x_out[0] = static_cast<T>(f[0] * m[0] + c[0]);
    x_out[1] = static_cast<T>(f[1] * m[1] + c[1]);
    if (JX_out)
      for (int a = 0; a < 2; ++a)
        for (int b = 0; b < 3; ++b) {
          const A chained = D::kExtra == 0 ? J[a * 3 + b] : Ju[a * 2] * J[b] + Ju[a * 2 + 1] * J[3 + b];
          JX_out[a * 3 + b] = zero_X(a, b) ? T(0) : static_cast<T>(f[a] * chained);
        }
    if (Jp_out) {
      for (int a = 0; a < 2; ++a) {
        T* row = Jp_out + a * kP;
        if (Focal == 1) {
          row[0] = static_cast<T>(m[a]);
        } else {
          row[0] = static_cast<T>(a == 0 ? m[0] : 0);
          row[1] = static_cast<T>(a == 1 ? m[1] : 0);
        }
        row[Focal] = static_cast<T>(a == 0 ? 1 : 0);
        row[Focal + 1] = static_cast<T>(a == 1 ? 1 : 0);
        for (int i = 0; i < D::kExtra; ++i)
          row[Focal + 2 + i] = D::zero(a, i) ? T(0) : static_cast<T>(f[a] * Jk[a * D::kExtra + i]);
      }
    }
  }
};

}  // namespace camera

// The op struct of one model: kName and kArgs from the IMGEOM_CAMERA_OP line below.
template <class Proj>
struct CameraProjectOp : OpTraits {
  static constexpr size_t kArity = 2;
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
