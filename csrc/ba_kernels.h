// The bundle-adjustment kernels of ba_kernels.cpp (its torch.ops.torch_imgeom.ba_* ops, with
// their argument checks) as C++ functions: ba_minimizer.cpp's loop calls them directly, without
// a trip through the dispatcher or Python.
#pragma once

#include <ATen/ATen.h>

#include <tuple>

namespace imgeom {
namespace ba {

// The loop keeps its tensors from one call to the next: `t` is reused where its shape and dtype
// match, allocated otherwise (an undefined tensor is allocated), huge pages advised for a
// large_output, zeroed when asked. Why: on a small problem the allocations and their tensor
// bookkeeping were most of a solve (dubrovnik-3-7: about 25 per iteration).
void reuse(at::Tensor& t, at::IntArrayRef sizes, const at::TensorOptions& options, bool large_output = false,
           bool zeroed = false);

// ba_eliminate's outputs: S (dense: (Cf nc)^2; empty without dense), rhs, blocks, ftf,
// point_inverse, etr.
struct Elimination {
  at::Tensor S, rhs, blocks, ftf, inv, etr;
};

// ba_eliminate(..., dense) into out's tensors.
void eliminate(const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& r, const at::Tensor& obs_camera,
               const at::Tensor& point_order, const at::Tensor& point_offsets, const at::Tensor& camera_damping,
               const at::Tensor& point_damping, int64_t num_cameras, bool dense, Elimination& out);

// ba_scale's column sums: the scaled Jacobian's squared column norms, the unscaled gradient.
struct ColumnSums {
  at::Tensor camera_norms, point_norms, camera_gradient, point_gradient;  // (Cf, nc), (Nf, 3)
};

// ba_scale with the scaled Jacobians written over Jc and Jp (contiguous), where the op returns
// new tensors; the sums into `sums`. Returns whether everything was finite. The loop's
// Jacobians are its own, and a copy of them was the largest allocation of a large solve.
bool scale_in_place(const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& r, const at::Tensor& obs_camera,
                    const at::Tensor& point_order, const at::Tensor& point_offsets, const at::Tensor& camera_scale,
                    const at::Tensor& point_scale, ColumnSums& sums);

// ba_back_substitute: y_points (Nf, 3) into y_points; returns the model part of the cost change.
double back_substitute(const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& r, const at::Tensor& obs_camera,
                       const at::Tensor& point_order, const at::Tensor& point_offsets,
                       const at::Tensor& point_inverse, const at::Tensor& etr, const at::Tensor& y_cameras,
                       at::Tensor& y_points);

// ba_schur_matvec: S x without forming S, (Cf * nc,), into out (not x).
void schur_matvec(const at::Tensor& Jc, const at::Tensor& Jp, const at::Tensor& obs_camera,
                  const at::Tensor& point_order, const at::Tensor& point_offsets, const at::Tensor& point_inverse,
                  const at::Tensor& ftf, const at::Tensor& x, at::Tensor& out);

}  // namespace ba
}  // namespace imgeom
