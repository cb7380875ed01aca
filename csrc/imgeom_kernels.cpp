// The torch_imgeom dispatcher ops: one line per op in IMGEOM_OPS_HERE below, in
// IMGEOM_ROTATION_OPS (imgeom_ops.h, kernels in imgeom_rotation_kernels.cpp) or in
// IMGEOM_CAMERA_OPS (imgeom_camera_ops.h: the projections' kernels in imgeom_camera_kernels.cpp and
// imgeom_fisheye_kernels.cpp, the unprojections' in imgeom_unproject_kernels.cpp).
//
// Each op's per-element math and declaration is a struct of imgeom_math.h; imgeom_ops.h turns
// it into its value, backward and Jacobian kernels (validation, broadcasting, parallel loops).
// Adding an op: its struct in imgeom_math.h, a line here, and its Op in Python
// (docs/adding_an_op.md).
#include <Python.h>

#include "imgeom_ops.h"
#include "imgeom_camera_ops.h"

// clang-format off
// The ops whose kernels are compiled in this file, and in imgeom_rotation_kernels.cpp (the
// Rodrigues ops, the heaviest to compile: two translation units build in parallel).
#define IMGEOM_OPS_HERE(X)                     \
  X(::imgeom::SincOp)                          \
  X(::imgeom::ParameterizeHomogeneousOp)       \
  X(::imgeom::DeparameterizeHomogeneousOp)     \
  X(::imgeom::NormalizeHomogeneousParameterOp) \
  X(::imgeom::VectorNormOp)                    \
  X(::imgeom::ProjectPointsOp)                 \
  X(::imgeom::ApplyHomographyOp)               \
  X(::imgeom::AffineTransformOp)
#define IMGEOM_OPS(X) IMGEOM_OPS_HERE(X) IMGEOM_ROTATION_OPS(X) IMGEOM_CAMERA_OPS(X)
// clang-format on

TORCH_LIBRARY(torch_imgeom, m) {
  IMGEOM_OPS(IMGEOM_DEFINE)
  // "op:args:min_sizes" of every op, for tests/test_contracts.py (the declarations agree with Python's).
  m.def("_signatures() -> str[]");
  // The kernels' thread count on the calling thread (0: torch's); returns the previous
  // override. The bundle adjuster runs torch's own ops on one thread and its kernels on these.
  m.def("_set_kernel_threads(int n) -> int");
  // Whether the kernels run their lane loops (imgeom_lane_loops.h); returns the previous setting.
  m.def("_set_lanes(bool on) -> bool");
  // Whether large outputs are written by non-temporal stores (imgeom_parallel.h's stream_outputs);
  // returns the previous setting.
  m.def("_set_streaming(bool on) -> bool");
}

namespace {
std::vector<std::string> signatures() {
  std::vector<std::string> out;
#define IMGEOM_SIGNATURE(Op) out.push_back(std::string(Op::kName) + "|" + Op::kArgs + "|" + Op::kMinSizes);
  IMGEOM_OPS(IMGEOM_SIGNATURE)
#undef IMGEOM_SIGNATURE
  return out;
}

int64_t set_kernel_threads(int64_t n) { return ::imgeom::set_kernel_threads(static_cast<int>(n)); }
bool set_lanes(bool on) { return ::imgeom::lanes_flag().exchange(on); }
bool set_streaming(bool on) { return ::imgeom::streaming_flag().exchange(on); }
}  // namespace

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) { IMGEOM_OPS_HERE(IMGEOM_IMPL) }
TORCH_LIBRARY_IMPL(torch_imgeom, CompositeExplicitAutograd, m) {
  m.impl("_signatures", &signatures);
  m.impl("_set_kernel_threads", &set_kernel_threads);
  m.impl("_set_lanes", &set_lanes);
  m.impl("_set_streaming", &set_streaming);
}

// `import torch_imgeom._C` loads this library, whose static initializers above register
// the ops with the dispatcher; the module itself is empty (no pybind: Dynamo traces
// torch.ops.torch_imgeom.* through the dispatcher).
extern "C" PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr, nullptr, nullptr, nullptr,
                                          nullptr};
  return PyModule_Create(&module_def);
}
