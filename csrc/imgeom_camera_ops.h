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

// Bundle adjustment's projection of one model behind a pose: x = project(params, R(w) X + t) for a
// camera row (w (3), t (3), params (P)), and its Jacobians J_camera (2, 6 + P) = [J_X' dR/dw, J_X',
// J_params] and J_X (2, 3) = J_X' R, in one pass (ba/cameras.py's ColmapCamera; its composed
// torch twin is the tested reference). Not an op of the registry: value and Jacobians only, for
// tensors that need no derivatives of their own (Python decides).
template <class Proj>
struct PosedCameraProjectOp : OpTraits {
  static constexpr size_t kArity = 2;
  static constexpr bool kRodrigues = true;  // of camera[0:3]
  static constexpr bool kLanes = Proj::kLanes;
  static constexpr int kP = Proj::kP;
  static std::vector<int64_t> out_tail(const int64_t*) { return {2}; }
  template <typename T> static void in_camera(const Elem<T, 2>& e, T* Xc) {
    rotate_with(e.k, e.in[0], e.in[1], Xc);
    for (int i = 0; i < 3; ++i) Xc[i] = Xc[i] + e.in[0][3 + i];
  }
  template <typename T> static void value(const Elem<T, 2>& e, T* out) {
    T Xc[3];
    in_camera(e, Xc);
    Proj::compute(e.in[0] + 6, Xc, out, static_cast<T*>(nullptr), static_cast<T*>(nullptr));
  }
  template <typename T> static void vjp(const Elem<T, 2>& e, const T* g, T* const* grads) {
    T x[2], Jc[2 * (6 + kP)], JX[6];
    T* jacs[2] = {Jc, JX};
    jacobians(e, x, jacs);
    for (int i = 0; i < 6 + kP; ++i) grads[0][i] = g[0] * Jc[i] + g[1] * Jc[6 + kP + i];
    for (int i = 0; i < 3; ++i) grads[1][i] = g[0] * JX[i] + g[1] * JX[3 + i];
  }
  template <typename T> static void jacobians(const Elem<T, 2>& e, T* out, T* const* jacs) {
    T Xc[3], Jw[9], R[9], Jp[2 * kP], JXc[6];
    in_camera(e, Xc);
    rotate_jacobian_omega_with(e.k, e.in[0], e.in[1], Jw);
    rotation_matrix_with(e.k, e.in[0], R);
    Proj::compute(e.in[0] + 6, Xc, out, Jp, JXc);
    constexpr int Q = 6 + kP;
    for (int r = 0; r < 2; ++r) {
      const T* a = JXc + 3 * r;
      T* Jc = jacs[0] + Q * r;
      for (int j = 0; j < 3; ++j) {
        Jc[j] = a[0] * Jw[j] + a[1] * Jw[3 + j] + a[2] * Jw[6 + j];
        Jc[3 + j] = a[j];
        jacs[1][3 * r + j] = a[0] * R[j] + a[1] * R[3 + j] + a[2] * R[6 + j];
      }
      for (int j = 0; j < kP; ++j) Jc[6 + j] = Jp[kP * r + j];
    }
  }
};

// "camera:<6 + P>;X:3", the posed op's arguments, by the model's P (the preprocessor cannot add).
#define IMGEOM_POSED_ARGS_2 "camera:8;X:3"
#define IMGEOM_POSED_ARGS_3 "camera:9;X:3"
#define IMGEOM_POSED_ARGS_4 "camera:10;X:3"
#define IMGEOM_POSED_ARGS_5 "camera:11;X:3"
#define IMGEOM_POSED_ARGS_6 "camera:12;X:3"
#define IMGEOM_POSED_ARGS_8 "camera:14;X:3"
#define IMGEOM_POSED_ARGS_12 "camera:18;X:3"
#define IMGEOM_POSED_ARGS_16 "camera:22;X:3"
#define IMGEOM_POSED_OP(Name, name, P, Proj)                     \
  struct PosedProject##Name##Op : PosedCameraProjectOp<Proj> {   \
    static constexpr const char* kName = "ba_project_" name;     \
    static constexpr const char* kArgs = IMGEOM_POSED_ARGS_##P;  \
  };

// One model: Project<Name>Op and Unproject<Name>Op, with its name and parameter count (cameras.py's
// declaration, checked by the signature test against Python's), and bundle adjustment's
// PosedProject<Name>Op.
#define IMGEOM_CAMERA_OP(Name, name, P, Focal, Fisheye, Distortion)                                     \
  struct Project##Name##Op : CameraProjectOp<camera::Projection<Focal, Fisheye, camera::Distortion>> {     \
    static_assert(camera::Projection<Focal, Fisheye, camera::Distortion>::kP == P, #Name " P");          \
    static constexpr const char* kName = "project_" name;                                               \
    static constexpr const char* kArgs = "params:" #P ";X:3";                                           \
  };                                                                                                    \
  struct Unproject##Name##Op : CameraUnprojectOp<camera::Unprojection<Focal, Fisheye, camera::Distortion>> { \
    static constexpr const char* kName = "unproject_" name;                                             \
    static constexpr const char* kArgs = "params:" #P ";x:2";                                           \
  };                                                                                                    \
  using Name##Projection = camera::Projection<Focal, Fisheye, camera::Distortion>;                      \
  IMGEOM_POSED_OP(Name, name, P, Name##Projection)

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
  };                                                                                               \
  using Name##Projection = camera::CustomProjection<Focal, camera::Map>;                           \
  IMGEOM_POSED_OP(Name, name, P, Name##Projection)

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
// Bundle adjustment's posed projections (csrc/ba_camera_kernels.cpp; not in IMGEOM_CAMERA_OPS).
#define IMGEOM_POSED_PROJECT_OP(X, Name) X(::imgeom::PosedProject##Name##Op)
#define IMGEOM_POSED_CAMERA_OPS(X) IMGEOM_CAMERA_MODELS(IMGEOM_POSED_PROJECT_OP, X)
// clang-format on
