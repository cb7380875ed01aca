// The camera ops: each COLMAP model's projection (imgeom_cameras.h) and unprojection
// (imgeom_unprojections.h) as op structs for the kernel templates of imgeom_ops.h, one line per
// model, and the lists of them that the translation units register.
#pragma once

#include "imgeom_cameras.h"
#include "imgeom_unprojections.h"

namespace imgeom {

// The op struct of one model's projection: kName and kArgs from its IMGEOM_CAMERA_OP line.
template <class Proj>
struct CameraProjectOp : OpTraits {
  static constexpr size_t kArity = 2;
  static constexpr bool kLanes = Proj::kLanes;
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

// The op struct of one model's unprojection: kName and kArgs from IMGEOM_CAMERA_OP.
template <class Unproj>
struct CameraUnprojectOp : OpTraits {
  using Proj = typename Unproj::Proj;
  static constexpr size_t kArity = 2;
  static constexpr int kP = Proj::kP;
  static std::vector<int64_t> out_tail(const int64_t*) { return {3}; }
  template <typename T> static void value(const Elem<T, 2>& e, T* out) { Unproj::point(e.in[0], e.in[1], out); }
  template <typename T> static void vjp(const Elem<T, 2>& e, const T* g, T* const* grads) {
    T U[3], Jp[3 * kP], Jx[6];
    Unproj::point(e.in[0], e.in[1], U);
    camera::inverse_jacobians<Proj>(e.in[0], U, Jp, Jx);
    for (int i = 0; i < kP; ++i) grads[0][i] = g[0] * Jp[i] + g[1] * Jp[kP + i] + g[2] * Jp[2 * kP + i];
    for (int j = 0; j < 2; ++j) grads[1][j] = g[0] * Jx[j] + g[1] * Jx[2 + j] + g[2] * Jx[4 + j];
  }
  template <typename T> static void jacobians(const Elem<T, 2>& e, T* out, T* const* jacs) {
    Unproj::point(e.in[0], e.in[1], out);
    camera::inverse_jacobians<Proj>(e.in[0], out, jacs[0], jacs[1]);
  }
};

// One model: Project<Name>Op and Unproject<Name>Op, with its name and parameter count (cameras.py's
// declaration, checked by the signature test against Python's).
#define IMGEOM_CAMERA_OP(Name, name, P, Focal, Fisheye, Distortion)                                     \
  struct Project##Name##Op : CameraProjectOp<camera::Projection<Focal, Fisheye, camera::Distortion>> {     \
    static_assert(camera::Projection<Focal, Fisheye, camera::Distortion>::kP == P, #Name " P");          \
    static constexpr const char* kName = "project_" name;                                               \
    static constexpr const char* kArgs = "params:" #P ";X:3";                                           \
  };                                                                                                    \
  struct Unproject##Name##Op : CameraUnprojectOp<camera::Unprojection<Focal, Fisheye, camera::Distortion>> { \
    static constexpr const char* kName = "unproject_" name;                                             \
    static constexpr const char* kArgs = "params:" #P ";x:2";                                           \
  };

// A custom map's model (no plane, no distortion of it; the map has its own inverse).
#define IMGEOM_CUSTOM_CAMERA_OP(Name, name, P, Focal, Map)                                         \
  struct Project##Name##Op : CameraProjectOp<camera::CustomProjection<Focal, camera::Map>> {          \
    static_assert(camera::CustomProjection<Focal, camera::Map>::kP == P, #Name " P");               \
    static constexpr const char* kName = "project_" name;                                          \
    static constexpr const char* kArgs = "params:" #P ";X:3";                                      \
  };                                                                                               \
  struct Unproject##Name##Op : CameraUnprojectOp<camera::CustomUnprojection<Focal, camera::Map>> {    \
    static constexpr const char* kName = "unproject_" name;                                        \
    static constexpr const char* kArgs = "params:" #P ";x:2";                                      \
  };

IMGEOM_CAMERA_OP(SimplePinhole, "simple_pinhole", 3, 1, false, NoDistortion)
IMGEOM_CAMERA_OP(Pinhole, "pinhole", 4, 2, false, NoDistortion)
IMGEOM_CAMERA_OP(SimpleRadial, "simple_radial", 4, 1, false, Radial<1>)
IMGEOM_CAMERA_OP(Radial, "radial", 5, 1, false, Radial<2>)
IMGEOM_CAMERA_OP(Opencv, "opencv", 8, 2, false, OpenCV)
IMGEOM_CAMERA_OP(OpencvFisheye, "opencv_fisheye", 8, 2, true, Radial<4>)
IMGEOM_CAMERA_OP(FullOpencv, "full_opencv", 12, 2, false, FullOpenCV)
IMGEOM_CAMERA_OP(SimpleRadialFisheye, "simple_radial_fisheye", 4, 1, true, Radial<1>)
IMGEOM_CAMERA_OP(RadialFisheye, "radial_fisheye", 5, 1, true, Radial<2>)
IMGEOM_CAMERA_OP(ThinPrismFisheye, "thin_prism_fisheye", 12, 2, true, ThinPrismFisheye)
IMGEOM_CAMERA_OP(RadTanThinPrismFisheye, "rad_tan_thin_prism_fisheye", 16, 2, true, RadTanThinPrismFisheye)
IMGEOM_CAMERA_OP(SimpleFisheye, "simple_fisheye", 3, 1, true, NoDistortion)
IMGEOM_CAMERA_OP(Fisheye, "fisheye", 4, 2, true, NoDistortion)
IMGEOM_CAMERA_OP(Fov, "fov", 5, 2, false, Fov)
IMGEOM_CUSTOM_CAMERA_OP(SimpleDivision, "simple_division", 4, 1, Division)
IMGEOM_CUSTOM_CAMERA_OP(Division, "division", 5, 2, Division)
IMGEOM_CUSTOM_CAMERA_OP(Eucm, "eucm", 6, 2, Eucm)
IMGEOM_CUSTOM_CAMERA_OP(Equirectangular, "equirectangular", 2, 0, Equirectangular)

}  // namespace imgeom

// clang-format off
// The models, M(X, Name) for each, in two halves of about equal compile time: the projections of
// the pinhole kind and the custom maps in imgeom_camera_kernels.cpp, of the fisheye kind in
// imgeom_fisheye_kernels.cpp, every unprojection in imgeom_unproject_kernels.cpp.
// cameras.CPP_MODELS names the same models on the Python side (a test checks the two agree).
#define IMGEOM_PINHOLE_CAMERA_MODELS(M, X) \
  M(X, SimplePinhole) \
  M(X, Pinhole) \
  M(X, SimpleRadial) \
  M(X, Radial) \
  M(X, Opencv) \
  M(X, FullOpencv) \
  M(X, Fov) \
  M(X, SimpleDivision) \
  M(X, Division) \
  M(X, Eucm) \
  M(X, Equirectangular)
#define IMGEOM_FISHEYE_CAMERA_MODELS(M, X) \
  M(X, OpencvFisheye) \
  M(X, SimpleRadialFisheye) \
  M(X, RadialFisheye) \
  M(X, ThinPrismFisheye) \
  M(X, RadTanThinPrismFisheye) \
  M(X, SimpleFisheye) \
  M(X, Fisheye)
#define IMGEOM_CAMERA_MODELS(M, X) IMGEOM_PINHOLE_CAMERA_MODELS(M, X) IMGEOM_FISHEYE_CAMERA_MODELS(M, X)
#define IMGEOM_PROJECT_OP(X, Name) X(::imgeom::Project##Name##Op)
#define IMGEOM_UNPROJECT_OP(X, Name) X(::imgeom::Unproject##Name##Op)
#define IMGEOM_PROJECT_AND_UNPROJECT_OPS(X, Name) X(::imgeom::Project##Name##Op) X(::imgeom::Unproject##Name##Op)
// X(Op) for each op: the projections of each half, every unprojection, all of them.
#define IMGEOM_PINHOLE_CAMERA_OPS(X) IMGEOM_PINHOLE_CAMERA_MODELS(IMGEOM_PROJECT_OP, X)
#define IMGEOM_FISHEYE_CAMERA_OPS(X) IMGEOM_FISHEYE_CAMERA_MODELS(IMGEOM_PROJECT_OP, X)
#define IMGEOM_UNPROJECT_CAMERA_OPS(X) IMGEOM_CAMERA_MODELS(IMGEOM_UNPROJECT_OP, X)
#define IMGEOM_CAMERA_OPS(X) IMGEOM_CAMERA_MODELS(IMGEOM_PROJECT_AND_UNPROJECT_OPS, X)
// clang-format on
