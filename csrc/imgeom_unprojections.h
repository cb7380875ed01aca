// COLMAP's unprojections (CamFromImg with 1 appended), the inverses of imgeom_cameras.h's
// projections: unproject_<model>(params (P), x (2)) -> the z = 1 point U (3), its Jacobians in
// params and x by the implicit function theorem at U, and their vector-Jacobian product. The
// math is cameras.py's (_unproject_value, _undistort, _inverse_jacobians), step for step in the
// dtype's arithmetic: Newton on the distortion from the distorted point with COLMAP's step clip,
// up to 100 steps, nan where it does not converge; the closed forms of the models that have one.
// One element at a time (Newton's step count differs from element to element).
#pragma once

#include <cmath>
#include <limits>

#include "imgeom_cameras.h"

namespace imgeom {
namespace camera {

// COLMAP's NormalFromFisheye (cameras.py's _normal_from_fisheye): uu tan(theta) / theta.
template <typename T>
inline void normal_from_fisheye(const T* uu, T* uv) {
  const T theta = std::sqrt(uu[0] * uu[0] + uu[1] * uu[1]), tct = theta * std::cos(theta);
  if (tct > T(kEps)) {
    const T s = std::sin(theta);
    uv[0] = uu[0] * s / tct, uv[1] = uu[1] * s / tct;
  } else {
    uv[0] = uu[0], uv[1] = uu[1];
  }
}

// Solve D(k, plane) = target for plane by Newton from D::start (the target; FOV's closed-form
// inverse), each step clipped to max(0.1 |plane|, 0.1) (COLMAP's trust region), until a step is
// below 4 eps (|plane| + 1) (cameras.py's _undistort): whether it converged within 100 steps.
template <class D, typename T>
inline bool undistort(const T* k, const T* target, T* plane) {
  const T tol = T(4) * std::numeric_limits<T>::epsilon();
  D::start(k, target, plane);
  for (int iteration = 0; iteration < 100; ++iteration) {
    T m[2], J[4], Jk[2 * (D::kExtra > 0 ? D::kExtra : 1)];
    D::apply(k, plane, m, J, Jk);
    const T b0 = m[0] - target[0], b1 = m[1] - target[1], det = J[0] * J[3] - J[1] * J[2];
    T s0 = (J[3] * b0 - J[1] * b1) / det, s1 = (J[0] * b1 - J[2] * b0) / det;
    const T floor = T(0.1), radius = std::max(T(0.1) * std::sqrt(plane[0] * plane[0] + plane[1] * plane[1]), floor);
    const T norm = std::sqrt(s0 * s0 + s1 * s1), clip = radius / (norm > radius ? norm : radius);
    s0 = s0 * clip, s1 = s1 * clip;
    plane[0] = plane[0] - s0, plane[1] = plane[1] - s1;
    const T size = std::sqrt(s0 * s0 + s1 * s1);
    if (size <= tol * (std::sqrt(plane[0] * plane[0] + plane[1] * plane[1]) + T(1))) return true;
    if (!(size == size)) return false;  // nan: it never converges (the torch path runs out its steps)
  }
  return false;
}

inline constexpr double kNan = std::numeric_limits<double>::quiet_NaN();

// The pinhole and fisheye kinds: ud = (x - c) / f, undistorted (Newton; no distortion: itself),
// then taken from the fisheye plane; nan where Newton fails.
template <int Focal, bool Fisheye, class D>
struct Unprojection {
  using Proj = Projection<Focal, Fisheye, D>;
  template <typename T>
  static void point(const T* p, const T* x, T* U) {
    const T f[2] = {p[0], Focal == 2 ? p[1] : p[0]};
    const T ud[2] = {(x[0] - p[Focal]) / f[0], (x[1] - p[Focal + 1]) / f[1]};
    T plane[2] = {ud[0], ud[1]};
    bool converged = true;
    if constexpr (D::kExtra > 0) converged = undistort<D>(p + Focal + 2, ud, plane);
    if constexpr (Fisheye) {
      normal_from_fisheye(plane, U);
    } else {
      U[0] = plane[0], U[1] = plane[1];
    }
    U[2] = T(1);
    if (!converged) U[0] = U[1] = U[2] = T(kNan);
  }
};

// The custom maps: ud = (x - c) / f (Focal 0: x itself), then the map's closed-form inverse.
template <int Focal, class Map>
struct CustomUnprojection {
  using Proj = CustomProjection<Focal, Map>;
  template <typename T>
  static void point(const T* p, const T* x, T* U) {
    const T f[2] = {Focal ? p[0] : T(1), Focal == 2 ? p[1] : (Focal ? p[0] : T(1))};
    const T c[2] = {Focal ? p[Focal] : T{}, Focal ? p[Focal + 1] : T{}};
    const T ud[2] = {(x[0] - c[0]) / f[0], (x[1] - c[1]) / f[1]};
    Map::unproject(p + Proj::kOffset, ud, U);
  }
};

// The inverse of a projection's pixels in U's (X, Y) at U, from its Jacobians there: J_x = J_u^-1
// and J_params = -J_u^-1 J_p, with z rows 0 (cameras.py's _inverse_jacobians). The projection's
// structural zeros carry over: an off-diagonal zero of J_u is one of its inverse, and an entry of
// J_u^-1 J_p whose every product has a structural zero factor is one.
template <class Proj, typename T>
inline void inverse_jacobians(const T* p, const T* U, T* Jp_out, T* Jx_out) {
  constexpr int P = Proj::kP;
  T x[2], Jp[2 * P], JX[6];
  Proj::compute(p, U, x, Jp, JX);
  const T a = JX[0], b = JX[1], c = JX[3], d = JX[4], det = a * d - b * c;
  constexpr bool zero_inverse[2][2] = {{false, Proj::zero_X(0, 1)}, {Proj::zero_X(1, 0), false}};
  const T inverse[2][2] = {{d / det, zero_inverse[0][1] ? T{} : -b / det},
                           {zero_inverse[1][0] ? T{} : -c / det, a / det}};
  for (int r = 0; r < 2; ++r) {
    for (int i = 0; i < P; ++i) {
      const bool zero = (zero_inverse[r][0] || Proj::zero_params(0, i)) && (zero_inverse[r][1] || Proj::zero_params(1, i));
      Jp_out[r * P + i] = zero ? T{} : -(inverse[r][0] * Jp[i] + inverse[r][1] * Jp[P + i]);
    }
    Jx_out[r * 2] = inverse[r][0], Jx_out[r * 2 + 1] = inverse[r][1];
  }
  for (int i = 0; i < P; ++i) Jp_out[2 * P + i] = T{};
  Jx_out[4] = Jx_out[5] = T{};
}

}  // namespace camera

}  // namespace imgeom
