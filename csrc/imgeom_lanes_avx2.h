// The AVX2 copy of the lane loops (imgeom_lane_loops.h with 32-byte vectors, compiled for AVX2),
// included inside namespace imgeom by imgeom_ops.h and by benchmarks/ops/layout_floor.cc: one place
// that says how the copy is made. No include guard, like imgeom_lane_loops.h.
#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace lanes_avx2 {
using VecF = F8;
using VecD = D4;
#include "imgeom_lane_loops.h"
}  // namespace lanes_avx2
#pragma GCC pop_options
