// What the lane loops (imgeom_lane_loops.h) take besides an op's math: shared by imgeom_ops.h and
// benchmarks/ops/layout_floor.cc, which runs the same loops without torch.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>

namespace imgeom {

// The largest row (of an input, the value, a Jacobian) a lane block holds: 27, d vec(R)/d omega.
constexpr int64_t kMaxLaneRow = 32;

// Rows of the inputs: element i of input j at base[j] + i * stride[j] (stride 0: shared).
template <typename T, size_t N>
struct LaneInputs {
  std::array<const T*, N> base;
  std::array<int64_t, N> stride, row;
  const int64_t* dims;
};

}  // namespace imgeom
