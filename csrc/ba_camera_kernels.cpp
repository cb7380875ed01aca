// Bundle adjustment's posed projections of COLMAP's models (PosedCameraProjectOp,
// imgeom_camera_ops.h): ba_project_<model>(camera, X) and ba_project_<model>_jacobians(camera, X),
// one pass from a camera row (w, t, params) and a world point to the pixel and both Jacobians. Not
// ops of the registry (no Python twin of their own, no autograd): torch_imgeom/ba/cameras.py calls
// them for tensors that need no derivatives, and its composed path is their tested reference.
#include "ba_projections.h"
#include "imgeom_ops.h"
#include "imgeom_camera_ops.h"

#define IMGEOM_POSED_DEFINE(Op)                               \
  m.def(::imgeom::Kernels<Op>::schema("").c_str());           \
  m.def(::imgeom::Kernels<Op>::schema("_jacobians").c_str());
#define IMGEOM_POSED_IMPL(Op)                            \
  m.impl(Op::kName, &::imgeom::Kernels<Op>::forward);    \
  m.impl((std::string(Op::kName) + "_jacobians").c_str(), ::imgeom::JacobiansKernel<Op>::value);

TORCH_LIBRARY_FRAGMENT(torch_imgeom, m) { IMGEOM_POSED_CAMERA_OPS(IMGEOM_POSED_DEFINE) }
TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) { IMGEOM_POSED_CAMERA_OPS(IMGEOM_POSED_IMPL) }

// Each model's functions for ba_minimize (ba_projections.h).
#define IMGEOM_POSED_REGISTER(Op) &&::imgeom::ba::register_projection<Op>(6 + Op::kP)
namespace {
const bool kPosedProjectionsRegistered = true IMGEOM_POSED_CAMERA_OPS(IMGEOM_POSED_REGISTER);
}  // namespace
