// The kernels of the Rodrigues ops (IMGEOM_ROTATION_OPS, imgeom_ops.h), in a translation unit of
// their own so that the build compiles them beside imgeom_kernels.cpp (their lane loops, two
// copies of each, are most of the extension's compile time). Their schemas are defined with
// every other op's in imgeom_kernels.cpp.
#include "ba_projections.h"
#include "imgeom_ops.h"

namespace imgeom {
namespace {

// J of the normalized projection with omega constant over runs of points (a camera (B, 1, 3)
// against its points (B, N, 3)): its Rodrigues coefficients, R and left Jacobian once per camera
// (normalized_jacobians_with_Jl), a block of cameras at a time, and the camera read in place
// (FlatInput::inner), never expanded.
// given: the caller's results (value, J_omega, J_t, J_X) or null (JacobianResults).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> normalized_jacobians_into(const at::Tensor& omega,
                                                                                     const at::Tensor& t,
                                                                                     const at::Tensor& X,
                                                                                     const at::Tensor* given) {
  using K = Kernels<ProjectPointsNormalizedOp>;
  const std::vector<at::Tensor> in{omega, t, X};
  const Checked c = check_call(K::signature(), in, "project_points_normalized_jacobians");
  Batch b = flatten_batch(in, {1, 1, 1}, /*allow_inner=*/true);
  JacobianResults results("project_points_normalized_jacobians_out", in, K::arg_names(), K::result_names(), given);
  at::Tensor value = results.take(b, {2}), J_omega = results.take(b, {2, 3}), J_t = results.take(b, {2, 3}),
             J_X = results.take(b, {2, 3});
  AT_DISPATCH_FLOATING_TYPES(X.scalar_type(), "torch_imgeom", [&] {
    const scalar_t *p0 = b.ptr<scalar_t>(0), *p1 = b.ptr<scalar_t>(1), *p2 = b.ptr<scalar_t>(2);
    const int64_t s0 = b.inputs[0].stride, s1 = b.inputs[1].stride, s2 = b.inputs[2].stride;
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* jw = J_omega.mutable_data_ptr<scalar_t>();
    scalar_t* jt = J_t.mutable_data_ptr<scalar_t>();
    scalar_t* jx = J_X.mutable_data_ptr<scalar_t>();
    const int64_t n0 = b.inputs[0].inner, n1 = b.inputs[1].inner, n2 = b.inputs[2].inner;
    auto row = [](const scalar_t* p, int64_t s, int64_t n, int64_t i) { return p + (n == 1 ? i : i / n) * s; };
    if (n0 == 1 && n1 == 1 && n2 == 1 && K::use_lanes(b, {2, 6, 6, 6})) {
      const LaneInputs<scalar_t, 3> x = K::lane_inputs<scalar_t>(b, c);
      const std::array<scalar_t*, 3> jac{jw, jt, jx};
      const std::array<int64_t, 3> jac_row{6, 6, 6};
      ::imgeom::parallel_for(0, b.numel, kGrain, [&](int64_t begin, int64_t end) {
        IMGEOM_LANES(jacobians_range<ProjectPointsNormalizedOp>(x, o, 2, jac, jac_row, begin, end));
      });
      return;
    }
    if (lanes_enabled()) {  // the lane code of the loop above, so both give the same bits
      const int64_t cameras = b.numel / n0;
      ::imgeom::parallel_for(0, cameras, std::max<int64_t>(1, kGrain / n0), [&](int64_t begin, int64_t end) {
        IMGEOM_LANES(normalized_jacobians_per_camera_range(p0, s0, n0, p1, s1, n1, p2, s2, n2, o, jw, jt, jx, begin,
                                                           end));
      });
      return;
    }
    if (n0 == 1) {
      for_each_with_rodrigues<ProjectPointsNormalizedOp>(
          b.numel, p0, s0, true, [&](int64_t i, const Rodrigues<scalar_t>& k) {
            normalized_jacobians_with(k, p0 + i * s0, row(p1, s1, n1, i), row(p2, s2, n2, i), o + 2 * i, jw + 6 * i,
                                      jt + 6 * i, jx + 6 * i);
          });
      return;
    }
    const int64_t cameras = b.numel / n0;
    ::imgeom::parallel_for(0, cameras, std::max<int64_t>(1, kGrain / n0), [&](int64_t begin, int64_t end) {
      RodriguesBlock<scalar_t> blk(p0, s0, false);
      scalar_t R[9], Jl[9];
      for (int64_t c0 = begin; c0 < end; c0 += kTrigBlock) {
        const int64_t m = std::min(kTrigBlock, end - c0);
        blk.fill(c0, m);
        for (int64_t e = 0; e < m; ++e) {
          const int64_t c = c0 + e;
          const scalar_t* w = p0 + c * s0;
          const Rodrigues<scalar_t>& k = blk.k[e];
          const scalar_t* tc = n1 == n0 ? p1 + c * s1 : nullptr;  // t per camera too (the usual case)
          rotation_matrix_with(k, w, R);
          left_jacobian_with(k, w, Jl);
          for (int64_t i = c * n0; i < (c + 1) * n0; ++i)
            normalized_jacobians_with_Jl(R, Jl, tc ? tc : row(p1, s1, n1, i), row(p2, s2, n2, i), o + 2 * i,
                                         jw + 6 * i, jt + 6 * i, jx + 6 * i);
        }
      }
    });
  });
  return {value, J_omega, J_t, J_X};
}
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> normalized_jacobians_per_camera(const at::Tensor& omega,
                                                                                           const at::Tensor& t,
                                                                                           const at::Tensor& X) {
  return normalized_jacobians_into(omega, t, X, nullptr);
}
void normalized_jacobians_per_camera_out(const at::Tensor& omega, const at::Tensor& t, const at::Tensor& X,
                                         const at::Tensor& value, const at::Tensor& J_omega, const at::Tensor& J_t,
                                         const at::Tensor& J_X) {
  const std::array<at::Tensor, 4> given{value, J_omega, J_t, J_X};
  normalized_jacobians_into(omega, t, X, given.data());
}

}  // namespace

template <>
struct JacobiansKernel<ProjectPointsNormalizedOp> {
  static constexpr auto value = &normalized_jacobians_per_camera;
  static constexpr auto out = &normalized_jacobians_per_camera_out;
};

// BAL's camera model projects by project_points_bal: its functions for ba_minimize.
const bool kBalProjectionRegistered = ba::register_projection<ProjectPointsBalOp>(9);

}  // namespace imgeom

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) { IMGEOM_ROTATION_OPS(IMGEOM_IMPL) }
