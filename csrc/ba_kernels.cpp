// Bundle adjustment's linear algebra: the Schur complement over the point blocks, point by
// point as Ceres's SchurEliminator (torch_imgeom/ba/linear.py has the math and the torch twin).
//
// Observations come grouped by point (point_order, point_offsets). Every camera quantity is
// accumulated per chunk of points in the chunk's own buffer and the buffers are summed in
// chunk order afterwards: parallel, and deterministic for a given number of threads.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include "ba_kernels.h"
#include "ba_projections.h"
#include "imgeom_parallel.h"
#include "imgeom_sleef.h"
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <map>
#include <string>
#include <type_traits>
#include <vector>

namespace imgeom {
namespace ba {

namespace generic {
#include "ba_loops.h"
}  // namespace generic

#if defined(__x86_64__) && defined(__GNUC__)
#define IMGEOM_BA_AVX2 1
#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace avx2 {
#include "ba_loops.h"
}  // namespace avx2
#pragma GCC pop_options
#endif

namespace {

using at::Tensor;
using ::imgeom::Chunks;

// The points in chunks of equal observation counts, for loops that cost the same per observation.
Chunks points_by_observations(const int64_t* offsets, int64_t Nf) {
  return Chunks::balanced(Nf, 64, [&](int64_t p) { return offsets[p + 1] - offsets[p] + 1; });
}

bool use_avx2() {
#ifdef IMGEOM_BA_AVX2
  return avx2_enabled();
#else
  return false;
#endif
}

void check(bool ok, const char* what) { TORCH_CHECK_VALUE(ok, "torch_imgeom.ba kernels: ", what); }

void check_inputs(const Tensor& Jc, const Tensor& Jp, const Tensor& obs_camera, const Tensor& point_order,
                  const Tensor& point_offsets) {
  check(Jc.dim() == 3 && Jc.size(1) == 2, "J_camera must have shape (O, 2, nc)");
  check(Jp.dim() == 3 && Jp.size(1) == 2 && Jp.size(2) == 3 && Jp.size(0) == Jc.size(0),
        "J_point must have shape (O, 2, 3) like J_camera");
  check(obs_camera.dim() == 1 && obs_camera.size(0) == Jc.size(0) && obs_camera.scalar_type() == at::kLong,
        "obs_camera must be int64 (O,)");
  check(point_order.dim() == 1 && point_order.scalar_type() == at::kLong, "point_order must be int64 (K,)");
  check(point_offsets.dim() == 1 && point_offsets.size(0) >= 1 && point_offsets.scalar_type() == at::kLong,
        "point_offsets must be int64 (Nf + 1,)");
  check(Jc.device().is_cpu() && Jp.scalar_type() == Jc.scalar_type(), "CPU tensors of one dtype");
  check(Jc.is_contiguous() && Jp.is_contiguous(), "contiguous Jacobians");
  check(obs_camera.is_contiguous() && point_order.is_contiguous() && point_offsets.is_contiguous(),
        "contiguous index tensors (obs_camera, point_order, point_offsets)");
  check(obs_camera.device().is_cpu() && point_order.device().is_cpu() && point_offsets.device().is_cpu(),
        "CPU index tensors");
}

// Every index in range, one pass each: the ops are public (torch.ops.torch_imgeom), and an index
// out of range would read or write outside the arrays. obs_camera: -1 (a fixed camera) or a free
// camera's slot; point_order: observations; point_offsets: 0, nondecreasing, ending at K.
void check_indices(const Tensor& obs_camera, const Tensor& point_order, const Tensor& point_offsets,
                   int64_t num_cameras) {
  const int64_t O = obs_camera.size(0), K = point_order.size(0), P = point_offsets.size(0);
  const int64_t* cam = obs_camera.const_data_ptr<int64_t>();
  for (int64_t i = 0; i < O; ++i)
    TORCH_CHECK_VALUE(cam[i] >= -1 && cam[i] < num_cameras, "torch_imgeom.ba kernels: obs_camera[", i, "] is ",
                      cam[i], ", expected -1 (fixed) or 0..", num_cameras - 1);
  const int64_t* order = point_order.const_data_ptr<int64_t>();
  for (int64_t i = 0; i < K; ++i)
    TORCH_CHECK_VALUE(order[i] >= 0 && order[i] < O, "torch_imgeom.ba kernels: point_order[", i, "] is ", order[i],
                      ", expected an observation 0..", O - 1);
  const int64_t* off = point_offsets.const_data_ptr<int64_t>();
  TORCH_CHECK_VALUE(off[0] == 0 && off[P - 1] == K, "torch_imgeom.ba kernels: point_offsets must run from 0 to ", K,
                    " (the length of point_order), got ", off[0], "..", off[P - 1]);
  for (int64_t i = 1; i < P; ++i)
    TORCH_CHECK_VALUE(off[i] >= off[i - 1], "torch_imgeom.ba kernels: point_offsets must be nondecreasing, got ",
                      off[i - 1], " then ", off[i], " at ", i);
}

// The arguments both elimination kernels take, checked once here.
void check_eliminate(const Tensor& Jc, const Tensor& Jp, const Tensor& r, const Tensor& obs_camera,
                     const Tensor& point_order, const Tensor& point_offsets, const Tensor& camera_damping,
                     const Tensor& point_damping, int64_t num_cameras) {
  check_inputs(Jc, Jp, obs_camera, point_order, point_offsets);
  const int64_t O = Jc.size(0), nc = Jc.size(2), Cf = num_cameras, Nf = point_offsets.size(0) - 1;
  check(Cf >= 0, "num_cameras must be nonnegative");
  check_indices(obs_camera, point_order, point_offsets, Cf);
  check(camera_damping.sizes() == at::IntArrayRef({Cf, nc}), "camera_damping must have shape (Cf, nc)");
  check(point_damping.sizes() == at::IntArrayRef({Nf, 3}), "point_damping must have shape (Nf, 3)");
  check(r.sizes() == at::IntArrayRef({O, 2}), "residuals must have shape (O, 2)");
  check(r.scalar_type() == Jc.scalar_type() && camera_damping.scalar_type() == Jc.scalar_type() &&
            point_damping.scalar_type() == Jc.scalar_type(),
        "residuals, camera_damping and point_damping of J_camera's dtype");
}

template <typename F>
void dispatch_nc(int64_t nc, const F& f) {
  if (nc == 9) return f(std::integral_constant<int, 9>());
  if (nc == 6) return f(std::integral_constant<int, 6>());
  return f(std::integral_constant<int, 0>());
}

// The elimination (its arguments checked, Jc, Jp and r contiguous) into S: dense ((Cf nc)^2),
// the blocks of listed camera pairs (pair_offsets, pair_columns: see ba_eliminate_pairs) or none
// (S empty), and (rhs, blocks, ftf, inv, etr): into out's tensors where they fit (reuse).
void run_eliminate(const Tensor& Jc, const Tensor& Jp, const Tensor& r, const Tensor& obs_camera,
                   const Tensor& point_order, const Tensor& point_offsets, const Tensor& camera_damping,
                   const Tensor& point_damping, int64_t num_cameras, bool dense, const int64_t* pair_offsets,
                   const int64_t* pair_columns, int64_t num_pairs, Elimination& out) {
  const int64_t O = Jc.size(0), nc = Jc.size(2), Cf = num_cameras, Nf = point_offsets.size(0) - 1;
  const auto opts = Jc.options();
  // S is the largest result (82 MB at 400 COLMAP images): huge pages (advise_huge_pages) took
  // ba_eliminate there from 154 to 110-130 ms (benchmarks, 1 thread).
  if (dense) reuse(out.S, {Cf * nc, Cf * nc}, opts, true);
  else if (pair_offsets) reuse(out.S, {num_pairs, nc, nc}, opts, true);
  else reuse(out.S, {0, 0}, opts);
  reuse(out.rhs, {Cf * nc}, opts);
  reuse(out.blocks, {Cf, nc, nc}, opts);
  reuse(out.ftf, {Cf, nc, nc}, opts);
  reuse(out.inv, {Nf, 3, 3}, opts);
  reuse(out.etr, {Nf, 3}, opts);
  const Tensor Dc2 = camera_damping.contiguous(), Dp2 = point_damping.contiguous();
  bool missing = false;
  AT_DISPATCH_FLOATING_TYPES(Jc.scalar_type(), "ba_eliminate", [&] {
    dispatch_nc(nc, [&](auto NC) {
      constexpr int kNC = decltype(NC)::value;
#ifdef IMGEOM_BA_AVX2
      auto* kernel = use_avx2() ? &avx2::eliminate<scalar_t, kNC> : &generic::eliminate<scalar_t, kNC>;
#else
      auto* kernel = &generic::eliminate<scalar_t, kNC>;
#endif
      kernel(Jc.const_data_ptr<scalar_t>(), Jp.const_data_ptr<scalar_t>(), r.const_data_ptr<scalar_t>(),
             obs_camera.const_data_ptr<int64_t>(), point_order.const_data_ptr<int64_t>(),
             point_offsets.const_data_ptr<int64_t>(), Dc2.const_data_ptr<scalar_t>(), Dp2.const_data_ptr<scalar_t>(),
             O, Cf, Nf, static_cast<int>(nc), dense, out.S.numel() ? out.S.mutable_data_ptr<scalar_t>() : nullptr,
             out.rhs.mutable_data_ptr<scalar_t>(), out.blocks.mutable_data_ptr<scalar_t>(),
             out.ftf.mutable_data_ptr<scalar_t>(), out.inv.mutable_data_ptr<scalar_t>(),
             out.etr.mutable_data_ptr<scalar_t>(), pair_offsets, pair_columns, num_pairs, &missing);
    });
  });
  TORCH_CHECK_VALUE(!missing, "torch_imgeom.ba kernels: two cameras share a point (or a camera has no diagonal) "
                              "but pair_columns does not list the pair");
}

std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> as_tuple(const Elimination& e) {
  return {e.S, e.rhs, e.blocks, e.ftf, e.inv, e.etr};
}

std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> ba_eliminate(
    const Tensor& Jc_in, const Tensor& Jp_in, const Tensor& r_in, const Tensor& obs_camera, const Tensor& point_order,
    const Tensor& point_offsets, const Tensor& camera_damping, const Tensor& point_damping, int64_t num_cameras,
    bool dense) {
  Elimination out;
  eliminate(Jc_in, Jp_in, r_in, obs_camera, point_order, point_offsets, camera_damping, point_damping, num_cameras,
            dense, out);
  return as_tuple(out);
}

// ba_eliminate with S as the lower blocks of the camera pairs that share a point (the sparse
// Schur complement): pair_offsets (Cf + 1) and pair_columns (num_pairs) list, per free camera ki,
// its partners kj <= ki sorted, the diagonal among them; S is (num_pairs, nc, nc) in that order.
std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> ba_eliminate_pairs(
    const Tensor& Jc_in, const Tensor& Jp_in, const Tensor& r_in, const Tensor& obs_camera, const Tensor& point_order,
    const Tensor& point_offsets, const Tensor& camera_damping, const Tensor& point_damping, int64_t num_cameras,
    const Tensor& pair_offsets, const Tensor& pair_columns) {
  const Tensor Jc = Jc_in.contiguous(), Jp = Jp_in.contiguous(), r = r_in.contiguous();
  check_eliminate(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_damping, point_damping, num_cameras);
  const int64_t Cf = num_cameras;
  check(pair_offsets.dim() == 1 && pair_offsets.size(0) == Cf + 1 && pair_offsets.scalar_type() == at::kLong &&
            pair_offsets.is_contiguous() && pair_offsets.device().is_cpu(),
        "pair_offsets must be a contiguous CPU int64 tensor (num_cameras + 1,)");
  check(pair_columns.dim() == 1 && pair_columns.scalar_type() == at::kLong && pair_columns.is_contiguous() &&
            pair_columns.device().is_cpu(),
        "pair_columns must be a contiguous CPU int64 tensor");
  const int64_t num_pairs = pair_columns.size(0);
  const int64_t* po = pair_offsets.const_data_ptr<int64_t>();
  const int64_t* pc = pair_columns.const_data_ptr<int64_t>();
  check(po[0] == 0 && po[Cf] == num_pairs, "pair_offsets must run from 0 to the length of pair_columns");
  for (int64_t k = 0; k < Cf; ++k) {
    TORCH_CHECK_VALUE(po[k + 1] >= po[k], "torch_imgeom.ba kernels: pair_offsets must be nondecreasing at ", k);
    for (int64_t i = po[k]; i < po[k + 1]; ++i)
      TORCH_CHECK_VALUE(pc[i] >= 0 && pc[i] <= k && (i == po[k] || pc[i] > pc[i - 1]),
                        "torch_imgeom.ba kernels: pair_columns of camera ", k,
                        " must be increasing partners 0..", k, ", got ", pc[i]);
  }
  Elimination out;
  run_eliminate(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_damping, point_damping, num_cameras, false,
                po, pc, num_pairs, out);
  return as_tuple(out);
}

// y_p = V_p^-1 (E_p^T r - sum_o W_o^T y_F) and, for the step s = -y, the model cost change
// -sum_o m_o . (r_o + m_o / 2) with m_o = J_o s (its point part zero for a fixed point).
double run_back_substitute(const Tensor& Jc_in, const Tensor& Jp_in, const Tensor& r_in, const Tensor& obs_camera,
                           const Tensor& point_order, const Tensor& point_offsets, const Tensor& point_inverse,
                           const Tensor& etr, const Tensor& y_cameras, Tensor& out) {
  const Tensor r = r_in.contiguous();
  const Tensor Jc = Jc_in.contiguous(), Jp = Jp_in.contiguous();
  check_inputs(Jc, Jp, obs_camera, point_order, point_offsets);
  const int64_t Nf = point_offsets.size(0) - 1, nc = Jc.size(2);
  check(point_inverse.sizes() == at::IntArrayRef({Nf, 3, 3}) && etr.sizes() == at::IntArrayRef({Nf, 3}),
        "point_inverse (Nf, 3, 3) and etr (Nf, 3)");
  check(nc > 0 && y_cameras.numel() % nc == 0, "y_cameras must have Cf * nc entries");
  check_indices(obs_camera, point_order, point_offsets, y_cameras.numel() / nc);
  check(y_cameras.scalar_type() == Jc.scalar_type() && point_inverse.scalar_type() == Jc.scalar_type() &&
            etr.scalar_type() == Jc.scalar_type() && r.scalar_type() == Jc.scalar_type() &&
            r.sizes() == at::IntArrayRef({Jc.size(0), 2}),
        "residuals (O, 2), point_inverse, etr and y_cameras of J_camera's dtype");
  const Tensor inv = point_inverse.contiguous(), e = etr.contiguous(), y = y_cameras.contiguous();
  reuse(out, {Nf, 3}, Jc.options());
  double model = 0;
  AT_DISPATCH_FLOATING_TYPES(Jc.scalar_type(), "ba_back_substitute", [&] {
    const scalar_t *J = Jc.const_data_ptr<scalar_t>(), *E = Jp.const_data_ptr<scalar_t>();
    const scalar_t *I = inv.const_data_ptr<scalar_t>(), *et = e.const_data_ptr<scalar_t>();
    const scalar_t *yc = y.const_data_ptr<scalar_t>(), *rv = r.const_data_ptr<scalar_t>();
    const int64_t *cam = obs_camera.const_data_ptr<int64_t>(), *order = point_order.const_data_ptr<int64_t>();
    const int64_t* off = point_offsets.const_data_ptr<int64_t>();
    const int64_t O = Jc.size(0);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    auto camera_part = [&](int64_t ob, scalar_t& z0, scalar_t& z1) {  // F_o y_F
      z0 = z1 = 0;
      const int64_t k = cam[ob];
      if (k < 0) return;
      const scalar_t* Jo = J + ob * 2 * nc;
      for (int64_t a = 0; a < nc; ++a) {
        z0 += Jo[a] * yc[k * nc + a];
        z1 += Jo[nc + a] * yc[k * nc + a];
      }
    };
    const Chunks ch = points_by_observations(off, Nf);
    std::vector<double> part(ch.count, 0.0);
    ::imgeom::parallel_for(0, ch.count, 1, [&](int64_t c0, int64_t c1) {
      for (int64_t c = c0; c < c1; ++c) {
        double acc = 0;
        for (int64_t p = ch.begin(c); p < ch.end(c); ++p) {
          scalar_t v[3] = {et[3 * p], et[3 * p + 1], et[3 * p + 2]};
          for (int64_t i = off[p]; i < off[p + 1]; ++i) {
            const int64_t ob = order[i];
            scalar_t z0, z1;
            camera_part(ob, z0, z1);
            const scalar_t* Eo = E + ob * 6;
            for (int q = 0; q < 3; ++q) v[q] -= Eo[q] * z0 + Eo[3 + q] * z1;
          }
          const scalar_t* Ip = I + 9 * p;
          scalar_t* yp = o + 3 * p;
          for (int q = 0; q < 3; ++q) yp[q] = Ip[3 * q] * v[0] + Ip[3 * q + 1] * v[1] + Ip[3 * q + 2] * v[2];
          for (int64_t i = off[p]; i < off[p + 1]; ++i) {  // m = J s = -(F y_F + E y_p)
            const int64_t ob = order[i];
            scalar_t z0, z1;
            camera_part(ob, z0, z1);
            const scalar_t* Eo = E + ob * 6;
            const double m0 = -(z0 + Eo[0] * yp[0] + Eo[1] * yp[1] + Eo[2] * yp[2]);
            const double m1 = -(z1 + Eo[3] * yp[0] + Eo[4] * yp[1] + Eo[5] * yp[2]);
            acc += m0 * (rv[2 * ob] + 0.5 * m0) + m1 * (rv[2 * ob + 1] + 0.5 * m1);
          }
        }
        part[c] = acc;
      }
    });
    for (int64_t c = 0; c < ch.count; ++c) model += part[c];
    std::vector<char> in_points(O, 0);  // observations of fixed points: camera part only
    for (int64_t i = 0; i < off[Nf]; ++i) in_points[order[i]] = 1;
    for (int64_t ob = 0; ob < O; ++ob) {
      if (in_points[ob] || cam[ob] < 0) continue;
      scalar_t z0, z1;
      camera_part(ob, z0, z1);
      model += (-double(z0)) * (rv[2 * ob] - 0.5 * z0) + (-double(z1)) * (rv[2 * ob + 1] - 0.5 * z1);
    }
  });
  return -model;
}

std::tuple<Tensor, Tensor> ba_back_substitute(const Tensor& Jc, const Tensor& Jp, const Tensor& r,
                                              const Tensor& obs_camera, const Tensor& point_order,
                                              const Tensor& point_offsets, const Tensor& point_inverse,
                                              const Tensor& etr, const Tensor& y_cameras) {
  Tensor out;
  const double model =
      run_back_substitute(Jc, Jp, r, obs_camera, point_order, point_offsets, point_inverse, etr, y_cameras, out);
  // A 0-dim tensor, not a float: a float output would be a constant under torch.compile.
  return {out, at::scalar_tensor(model, at::kDouble)};
}

void run_schur_matvec(const Tensor& Jc_in, const Tensor& Jp_in, const Tensor& obs_camera, const Tensor& point_order,
                      const Tensor& point_offsets, const Tensor& point_inverse, const Tensor& ftf, const Tensor& x_in,
                      Tensor& out) {
  const Tensor Jc = Jc_in.contiguous(), Jp = Jp_in.contiguous();
  check_inputs(Jc, Jp, obs_camera, point_order, point_offsets);
  const int64_t Nf = point_offsets.size(0) - 1, nc = Jc.size(2), Cf = ftf.size(0);
  check(ftf.sizes() == at::IntArrayRef({Cf, nc, nc}) && x_in.numel() == Cf * nc, "ftf (Cf, nc, nc) and x (Cf * nc)");
  check(point_inverse.sizes() == at::IntArrayRef({Nf, 3, 3}), "point_inverse must have shape (Nf, 3, 3)");
  check(ftf.scalar_type() == Jc.scalar_type() && x_in.scalar_type() == Jc.scalar_type() &&
            point_inverse.scalar_type() == Jc.scalar_type(),
        "point_inverse, ftf and x of J_camera's dtype");
  check_indices(obs_camera, point_order, point_offsets, Cf);
  const Tensor inv = point_inverse.contiguous(), F = ftf.contiguous(), x = x_in.contiguous();
  TORCH_CHECK(!out.defined() || !out.is_same(x_in), "ba_schur_matvec: out must not be x");
  reuse(out, {Cf * nc}, Jc.options());
  AT_DISPATCH_FLOATING_TYPES(Jc.scalar_type(), "ba_schur_matvec", [&] {
    const scalar_t *J = Jc.const_data_ptr<scalar_t>(), *E = Jp.const_data_ptr<scalar_t>();
    const scalar_t *I = inv.const_data_ptr<scalar_t>(), *Fp = F.const_data_ptr<scalar_t>();
    const scalar_t* xv = x.const_data_ptr<scalar_t>();
    const int64_t *cam = obs_camera.const_data_ptr<int64_t>(), *order = point_order.const_data_ptr<int64_t>();
    const int64_t* off = point_offsets.const_data_ptr<int64_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for (int64_t k = 0; k < Cf; ++k)
      for (int64_t a = 0; a < nc; ++a) {
        scalar_t s = 0;
        for (int64_t q = 0; q < nc; ++q) s += Fp[k * nc * nc + a * nc + q] * xv[k * nc + q];
        o[k * nc + a] = s;
      }
    const Chunks ch = points_by_observations(off, Nf);
    std::vector<scalar_t> part(ch.count * Cf * nc, scalar_t(0));
    ::imgeom::parallel_for(0, ch.count, 1, [&](int64_t c0, int64_t c1) {
      for (int64_t c = c0; c < c1; ++c) {
        scalar_t* acc = part.data() + c * Cf * nc;
        for (int64_t p = ch.begin(c); p < ch.end(c); ++p) {
          scalar_t u[3] = {0, 0, 0};
          for (int64_t i = off[p]; i < off[p + 1]; ++i) {
            const int64_t ob = order[i], k = cam[ob];
            if (k < 0) continue;
            const scalar_t* Jo = J + ob * 2 * nc;
            const scalar_t* Eo = E + ob * 6;
            scalar_t z0 = 0, z1 = 0;
            for (int64_t a = 0; a < nc; ++a) {
              z0 += Jo[a] * xv[k * nc + a];
              z1 += Jo[nc + a] * xv[k * nc + a];
            }
            for (int q = 0; q < 3; ++q) u[q] += Eo[q] * z0 + Eo[3 + q] * z1;
          }
          const scalar_t* Ip = I + 9 * p;
          const scalar_t w[3] = {Ip[0] * u[0] + Ip[1] * u[1] + Ip[2] * u[2], Ip[3] * u[0] + Ip[4] * u[1] + Ip[5] * u[2],
                                 Ip[6] * u[0] + Ip[7] * u[1] + Ip[8] * u[2]};
          for (int64_t i = off[p]; i < off[p + 1]; ++i) {
            const int64_t ob = order[i], k = cam[ob];
            if (k < 0) continue;
            const scalar_t* Jo = J + ob * 2 * nc;
            const scalar_t* Eo = E + ob * 6;
            const scalar_t z0 = Eo[0] * w[0] + Eo[1] * w[1] + Eo[2] * w[2];
            const scalar_t z1 = Eo[3] * w[0] + Eo[4] * w[1] + Eo[5] * w[2];
            for (int64_t a = 0; a < nc; ++a) acc[k * nc + a] -= Jo[a] * z0 + Jo[nc + a] * z1;
          }
        }
      }
    });
    for (int64_t c = 0; c < ch.count; ++c)
      for (int64_t i = 0; i < Cf * nc; ++i) o[i] += part[c * Cf * nc + i];
  });
}

Tensor ba_schur_matvec(const Tensor& Jc, const Tensor& Jp, const Tensor& obs_camera, const Tensor& point_order,
                       const Tensor& point_offsets, const Tensor& point_inverse, const Tensor& ftf, const Tensor& x) {
  Tensor out;
  run_schur_matvec(Jc, Jp, obs_camera, point_order, point_offsets, point_inverse, ftf, x, out);
  return out;
}

// Scaled Jacobians (columns times camera_scale / point_scale), the squared column norms of the
// scaled Jacobian, the gradient J^T r of the unscaled one, and whether everything is finite.
// in_place: the scaled Jacobians overwrite Jc_in and Jp_in (contiguous), and are returned. Safe:
// each entry is read (for the checks, the norms and the gradient) before its own slot is written.
// The sums go into `sums`' tensors where they fit (reuse).
bool run_scale(const Tensor& Jc_in, const Tensor& Jp_in, const Tensor& r_in, const Tensor& obs_camera,
               const Tensor& point_order, const Tensor& point_offsets, const Tensor& camera_scale_in,
               const Tensor& point_scale_in, bool in_place, Tensor& Jcs, Tensor& Jps, ColumnSums& sums) {
  TORCH_CHECK(!in_place || (Jc_in.is_contiguous() && Jp_in.is_contiguous()), "ba_scale: in place needs contiguous Jacobians");
  const Tensor Jc = Jc_in.contiguous(), Jp = Jp_in.contiguous(), r = r_in.contiguous();
  check_inputs(Jc, Jp, obs_camera, point_order, point_offsets);
  const int64_t O = Jc.size(0), nc = Jc.size(2), Nf = point_offsets.size(0) - 1;
  const int64_t Cf = camera_scale_in.size(0);
  check(camera_scale_in.sizes() == at::IntArrayRef({Cf, nc}) && point_scale_in.sizes() == at::IntArrayRef({Nf, 3}),
        "camera_scale (Cf, nc) and point_scale (Nf, 3)");
  check(r.sizes() == at::IntArrayRef({O, 2}) && r.scalar_type() == Jc.scalar_type() &&
            camera_scale_in.scalar_type() == Jc.scalar_type() && point_scale_in.scalar_type() == Jc.scalar_type(),
        "residuals (O, 2), camera_scale and point_scale of J_camera's dtype");
  check_indices(obs_camera, point_order, point_offsets, Cf);
  const Tensor cs = camera_scale_in.contiguous(), ps = point_scale_in.contiguous();
  Jcs = in_place ? Jc : at::empty_like(Jc);
  Jps = in_place ? Jp : at::empty_like(Jp);
  for (Tensor* t : {&sums.camera_norms, &sums.camera_gradient}) reuse(*t, {Cf, nc}, Jc.options(), false, true);
  for (Tensor* t : {&sums.point_norms, &sums.point_gradient}) reuse(*t, {Nf, 3}, Jc.options(), false, true);
  const Tensor &cnorm = sums.camera_norms, &pnorm = sums.point_norms, &cgrad = sums.camera_gradient,
               &pgrad = sums.point_gradient;
  bool finite = true;
  AT_DISPATCH_FLOATING_TYPES(Jc.scalar_type(), "ba_scale", [&] {
    const scalar_t *J = Jc.const_data_ptr<scalar_t>(), *E = Jp.const_data_ptr<scalar_t>(), *rv = r.const_data_ptr<scalar_t>();
    const scalar_t *csp = cs.const_data_ptr<scalar_t>(), *psp = ps.const_data_ptr<scalar_t>();
    scalar_t *Js = Jcs.mutable_data_ptr<scalar_t>(), *Es = Jps.mutable_data_ptr<scalar_t>();
    const int64_t *cam = obs_camera.const_data_ptr<int64_t>(), *order = point_order.const_data_ptr<int64_t>();
    const int64_t* off = point_offsets.const_data_ptr<int64_t>();
    Chunks ch(O);
    std::vector<scalar_t> part_norm(ch.count * Cf * nc, 0), part_grad(ch.count * Cf * nc, 0);
    std::vector<char> part_finite(ch.count, 1);
    ::imgeom::parallel_for(0, ch.count, 1, [&](int64_t c0, int64_t c1) {
      for (int64_t c = c0; c < c1; ++c) {
        scalar_t* nrm = part_norm.data() + c * Cf * nc;
        scalar_t* grd = part_grad.data() + c * Cf * nc;
        bool ok = true;
        for (int64_t o = ch.begin(c); o < ch.end(c); ++o) {
          const int64_t k = cam[o];
          const scalar_t r0 = rv[2 * o], r1 = rv[2 * o + 1];
          ok = ok && std::isfinite(r0) && std::isfinite(r1);
          for (int64_t a = 0; a < 2 * nc; ++a) ok = ok && std::isfinite(J[o * 2 * nc + a]);
          for (int a = 0; a < 6; ++a) ok = ok && std::isfinite(E[o * 6 + a]);
          for (int64_t a = 0; a < nc; ++a) {
            const scalar_t j0 = J[o * 2 * nc + a], j1 = J[o * 2 * nc + nc + a];
            const scalar_t sc = k >= 0 ? csp[k * nc + a] : scalar_t(0);
            Js[o * 2 * nc + a] = j0 * sc;
            Js[o * 2 * nc + nc + a] = j1 * sc;
            if (k >= 0) {
              nrm[k * nc + a] += (j0 * j0 + j1 * j1) * sc * sc;
              grd[k * nc + a] += j0 * r0 + j1 * r1;
            }
          }
        }
        part_finite[c] = ok;
      }
    });
    scalar_t *cn = cnorm.mutable_data_ptr<scalar_t>(), *cg = cgrad.mutable_data_ptr<scalar_t>();
    for (int64_t c = 0; c < ch.count; ++c) {
      finite = finite && part_finite[c];
      for (int64_t i = 0; i < Cf * nc; ++i) {
        cn[i] += part_norm[c * Cf * nc + i];
        cg[i] += part_grad[c * Cf * nc + i];
      }
    }
    scalar_t *pn = pnorm.mutable_data_ptr<scalar_t>(), *pg = pgrad.mutable_data_ptr<scalar_t>();
    // points: their observations are grouped, so no two chunks write one point
    ::imgeom::parallel_for(0, Nf, 256, [&](int64_t p0, int64_t p1) {
      for (int64_t p = p0; p < p1; ++p)
        for (int64_t i = off[p]; i < off[p + 1]; ++i) {
          const int64_t o = order[i];
          const scalar_t r0 = rv[2 * o], r1 = rv[2 * o + 1];
          for (int q = 0; q < 3; ++q) {
            const scalar_t e0 = E[o * 6 + q], e1 = E[o * 6 + 3 + q], sc = psp[3 * p + q];
            Es[o * 6 + q] = e0 * sc;
            Es[o * 6 + 3 + q] = e1 * sc;
            pn[3 * p + q] += (e0 * e0 + e1 * e1) * sc * sc;
            pg[3 * p + q] += e0 * r0 + e1 * r1;
          }
        }
    });
    // observations of fixed points: no point columns
    std::vector<char> in_points(O, 0);
    for (int64_t i = 0; i < off[Nf]; ++i) in_points[order[i]] = 1;
    for (int64_t o = 0; o < O; ++o)
      if (!in_points[o]) std::fill(Es + o * 6, Es + o * 6 + 6, scalar_t(0));
  });
  return finite;
}

std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> ba_scale(
    const Tensor& Jc, const Tensor& Jp, const Tensor& r, const Tensor& obs_camera, const Tensor& point_order,
    const Tensor& point_offsets, const Tensor& camera_scale, const Tensor& point_scale) {
  Tensor Jcs, Jps;
  ColumnSums sums;
  const bool finite =
      run_scale(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_scale, point_scale, false, Jcs, Jps, sums);
  return {Jcs,
          Jps,
          sums.camera_norms,
          sums.point_norms,
          sums.camera_gradient,
          sums.point_gradient,
          at::scalar_tensor(finite, at::kBool)};
}

}  // namespace

// ba_kernels.h: the kernels as ba_minimizer.cpp's loop calls them, into its reused tensors.
void reuse(Tensor& t, at::IntArrayRef sizes, const at::TensorOptions& options, bool large_output, bool zeroed) {
  if (!t.defined() || t.sizes() != sizes || t.scalar_type() != options.dtype().toScalarType()) {
    t = large_output ? ::imgeom::empty_output(sizes, options) : at::empty(sizes, options);
  }
  if (zeroed) {  // raw: zero_() is a dispatch, and the loop's tensors are contiguous and its own
    TORCH_INTERNAL_ASSERT(t.is_contiguous());
    std::memset(t.data_ptr(), 0, t.nbytes());
  }
}

void eliminate(const Tensor& Jc_in, const Tensor& Jp_in, const Tensor& r_in, const Tensor& obs_camera,
               const Tensor& point_order, const Tensor& point_offsets, const Tensor& camera_damping,
               const Tensor& point_damping, int64_t num_cameras, bool dense, Elimination& out) {
  const Tensor Jc = Jc_in.contiguous(), Jp = Jp_in.contiguous(), r = r_in.contiguous();
  check_eliminate(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_damping, point_damping, num_cameras);
  run_eliminate(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_damping, point_damping, num_cameras, dense,
                nullptr, nullptr, 0, out);
}

bool scale_in_place(const Tensor& Jc, const Tensor& Jp, const Tensor& r, const Tensor& obs_camera,
                    const Tensor& point_order, const Tensor& point_offsets, const Tensor& camera_scale,
                    const Tensor& point_scale, ColumnSums& sums) {
  Tensor Jcs, Jps;
  return run_scale(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_scale, point_scale, true, Jcs, Jps, sums);
}

double back_substitute(const Tensor& Jc, const Tensor& Jp, const Tensor& r, const Tensor& obs_camera,
                       const Tensor& point_order, const Tensor& point_offsets, const Tensor& point_inverse,
                       const Tensor& etr, const Tensor& y_cameras, Tensor& y_points) {
  return run_back_substitute(Jc, Jp, r, obs_camera, point_order, point_offsets, point_inverse, etr, y_cameras,
                             y_points);
}

// The registry of ba_projections.h: filled while the library loads (each kernel translation unit's
// static initializers), read afterwards.
std::map<std::string, ProjectionFunctions>& projection_registry() {
  static std::map<std::string, ProjectionFunctions> registry;
  return registry;
}

void register_projection_functions(const std::string& qualified_name, const ProjectionFunctions& functions) {
  projection_registry()[qualified_name] = functions;
}

const ProjectionFunctions* find_projection_functions(const std::string& qualified_name) {
  const auto& registry = projection_registry();
  const auto found = registry.find(qualified_name);
  return found == registry.end() ? nullptr : &found->second;
}

void schur_matvec(const Tensor& Jc, const Tensor& Jp, const Tensor& obs_camera, const Tensor& point_order,
                  const Tensor& point_offsets, const Tensor& point_inverse, const Tensor& ftf, const Tensor& x,
                  Tensor& out) {
  run_schur_matvec(Jc, Jp, obs_camera, point_order, point_offsets, point_inverse, ftf, x, out);
}

}  // namespace ba
}  // namespace imgeom

TORCH_LIBRARY_FRAGMENT(torch_imgeom, m) {
  m.def(
      "ba_eliminate(Tensor J_camera, Tensor J_point, Tensor residuals, Tensor obs_camera, Tensor point_order, "
      "Tensor point_offsets, Tensor camera_damping, Tensor point_damping, int num_cameras, bool dense) -> "
      "(Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "ba_eliminate_pairs(Tensor J_camera, Tensor J_point, Tensor residuals, Tensor obs_camera, Tensor point_order, "
      "Tensor point_offsets, Tensor camera_damping, Tensor point_damping, int num_cameras, Tensor pair_offsets, "
      "Tensor pair_columns) -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "ba_back_substitute(Tensor J_camera, Tensor J_point, Tensor residuals, Tensor obs_camera, Tensor point_order, "
      "Tensor point_offsets, Tensor point_inverse, Tensor etr, Tensor y_cameras) -> (Tensor, Tensor)");
  m.def(
      "ba_scale(Tensor J_camera, Tensor J_point, Tensor residuals, Tensor obs_camera, Tensor point_order, "
      "Tensor point_offsets, Tensor camera_scale, Tensor point_scale) -> "
      "(Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "ba_schur_matvec(Tensor J_camera, Tensor J_point, Tensor obs_camera, Tensor point_order, "
      "Tensor point_offsets, Tensor point_inverse, Tensor ftf, Tensor x) -> Tensor");
}

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) {
  m.impl("ba_eliminate", &imgeom::ba::ba_eliminate);
  m.impl("ba_eliminate_pairs", &imgeom::ba::ba_eliminate_pairs);
  m.impl("ba_back_substitute", &imgeom::ba::ba_back_substitute);
  m.impl("ba_schur_matvec", &imgeom::ba::ba_schur_matvec);
  m.impl("ba_scale", &imgeom::ba::ba_scale);
}
