// The solvers' stop codes in C++ (refine_kernels.cpp, ba_minimizer.cpp): torch_imgeom.lm.Status,
// which tests/test_differentiable_solvers.py holds this enum to.
#pragma once

#include <cstdint>

namespace imgeom {

// torch_imgeom.lm.Status
enum : int64_t {
  RUNNING = 0,
  FUNCTION_TOLERANCE = 1,
  GRADIENT_TOLERANCE = 2,
  PARAMETER_TOLERANCE = 3,
  MIN_TRUST_REGION_RADIUS = 4,
  MAX_ITERATIONS = 5,
  NUMERICAL_FAILURE = 6,
  TOO_FEW_RESIDUALS = 7,
  POINTS_BEHIND_CAMERA = 8,
  SKIPPED = 9,
};

}  // namespace imgeom
