// The bundle-adjustment kernels of ba_kernels.cpp (its torch.ops.torch_imgeom.ba_* ops, with
// their argument checks) as C++ functions: ba_minimizer.cpp's loop calls them directly, without
// a trip through the dispatcher or Python.
#pragma once

#include <ATen/ATen.h>

#include <tuple>

namespace imgeom {
namespace ba {

// ba_eliminate(..., dense=True): (S, rhs, blocks, ftf, point_inverse, etr).
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> eliminate_dense(
    const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& r, const at::Tensor& obs_camera,
    const at::Tensor& point_order, const at::Tensor& point_offsets, const at::Tensor& camera_damping,
    const at::Tensor& point_damping, int64_t num_cameras);

// ba_scale with the scaled Jacobians written over Jc and Jp (contiguous), where the op returns
// new tensors: (camera norms, point norms, camera gradient, point gradient, finite). The loop's
// Jacobians are its own, and a copy of them was the largest allocation of a large solve.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> scale_in_place(
    const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& r, const at::Tensor& obs_camera,
    const at::Tensor& point_order, const at::Tensor& point_offsets, const at::Tensor& camera_scale,
    const at::Tensor& point_scale);

// ba_back_substitute: (y_points, model part of the cost change as a 0-dim float64 tensor).
std::tuple<at::Tensor, at::Tensor> back_substitute(const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& r,
                                                   const at::Tensor& obs_camera, const at::Tensor& point_order,
                                                   const at::Tensor& point_offsets, const at::Tensor& point_inverse,
                                                   const at::Tensor& etr, const at::Tensor& y_cameras);

// ba_eliminate(..., dense=False): S not formed (empty), the rest as eliminate_dense.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> eliminate_points(
    const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& r, const at::Tensor& obs_camera,
    const at::Tensor& point_order, const at::Tensor& point_offsets, const at::Tensor& camera_damping,
    const at::Tensor& point_damping, int64_t num_cameras);

// ba_schur_matvec: S x without forming S, (Cf * nc,).
at::Tensor schur_matvec(const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& obs_camera,
                        const at::Tensor& point_order, const at::Tensor& point_offsets,
                        const at::Tensor& point_inverse, const at::Tensor& ftf, const at::Tensor& x);

}  // namespace ba
}  // namespace imgeom
