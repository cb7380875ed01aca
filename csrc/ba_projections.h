// A camera model's projection as plain functions of one observation, for ba_minimize on a small
// problem: there the projection op's dispatch, checks and output tensors cost more than its
// arithmetic (dubrovnik-3-7, 19 observations: the Jacobian op took about 20 us a call, most of an
// iteration). The translation units that compile an op's kernels register its functions here
// (register_projection_functions, at load time), under the op's qualified name.
#pragma once

#include <cstdint>
#include <string>
#include <type_traits>

#include "imgeom_math.h"

namespace imgeom {
namespace ba {

// x = project(camera, X) (2,), and with it J_camera (2, P) and J_X (2, 3), row-major: the op's
// value and _jacobians for one row.
template <typename T>
struct PointProjection {
  void (*value)(const T* camera, const T* X, T* x) = nullptr;
  void (*jacobians)(const T* camera, const T* X, T* x, T* J_camera, T* J_X) = nullptr;
};

struct ProjectionFunctions {
  int64_t P = 0;  // the camera row's size
  PointProjection<float> f32;
  PointProjection<double> f64;
  template <typename T>
  const PointProjection<T>& of() const {
    if constexpr (std::is_same_v<T, float>) {
      return f32;
    } else {
      return f64;
    }
  }
};

// Registers (or replaces) the functions of the op "namespace::name" (ba_kernels.cpp).
void register_projection_functions(const std::string& qualified_name, const ProjectionFunctions& functions);
// The functions registered for the op, or nullptr.
const ProjectionFunctions* find_projection_functions(const std::string& qualified_name);

// One element of Op (two inputs: the camera row, omega first when Op::kRodrigues, and X), with
// the Rodrigues coefficients the op's own loops compute for it (derivatives for the Jacobians).
template <class Op, typename T>
void project_value(const T* camera, const T* X, T* x) {
  const Elem<T, 2> e{{camera, X}, nullptr, Op::kRodrigues ? rodrigues(camera, false) : Rodrigues<T>{}};
  Op::value(e, x);
}
template <class Op, typename T>
void project_jacobians(const T* camera, const T* X, T* x, T* J_camera, T* J_X) {
  const Elem<T, 2> e{{camera, X}, nullptr, Op::kRodrigues ? rodrigues(camera, true) : Rodrigues<T>{}};
  T* jacs[2] = {J_camera, J_X};
  Op::jacobians(e, x, jacs);
}

// Op's functions (its camera row of P scalars), registered by the op's translation unit:
//   static const bool registered = register_projection<SomeOp>(9);
template <class Op>
bool register_projection(int64_t P) {
  ProjectionFunctions f;
  f.P = P;
  f.f32 = {&project_value<Op, float>, &project_jacobians<Op, float>};
  f.f64 = {&project_value<Op, double>, &project_jacobians<Op, double>};
  register_projection_functions(std::string("torch_imgeom::") + Op::kName, f);
  return true;
}

}  // namespace ba
}  // namespace imgeom
