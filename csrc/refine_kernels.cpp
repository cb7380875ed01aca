// refine_pose on the C++ path: every camera's Levenberg-Marquardt loop to its end, in C++.
//
// The batched Python minimizer (torch_imgeom/refine/minimizer.py) runs a few dozen torch ops per
// iteration for the whole batch and materializes J (B, N, 2, 6); here each camera is solved on
// its own, one pass over its points per evaluation giving cost, J^T J (6x6) and J^T r without
// writing J, a 6x6 Cholesky, and no Python between iterations. The rules are the Python
// minimizer's, one for one (tests/test_refine.py compares the two): Ceres's LM strategy and
// termination tests, the statuses of torch_imgeom.lm.Status, a step that puts a kept point
// behind the camera rejected (its cost is nan).
#include <ATen/ATen.h>
#include <ATen/AccumulateType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "imgeom_math.h"
#include "imgeom_shapes.h"
#include "imgeom_parallel.h"
#include "imgeom_sleef.h"
#include "lm_cholesky.h"
#include "lm_status.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace imgeom {
namespace refine {
// One camera's evaluation (refine_loops.h): cost, J^T r, J^T J's lower triangle row by row.
struct Sums {
  double cost, g[6], JtJ[21];
  bool masked_behind, behind;
};
// The generic copy passes 32-byte vectors between its own inline helpers (-Wno-psabi: setup.py).
namespace generic {
#include "refine_loops.h"
}  // namespace generic
#if defined(__x86_64__) && defined(__GNUC__)
#define IMGEOM_REFINE_AVX2 1
#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace avx2 {
#include "refine_loops.h"
}  // namespace avx2
#pragma GCC pop_options
#endif
}  // namespace refine

namespace {

namespace generic = refine::generic;
#ifdef IMGEOM_REFINE_AVX2
namespace avx2 = refine::avx2;
#else
namespace avx2 = refine::generic;
#endif

bool use_avx2() {
#ifdef IMGEOM_REFINE_AVX2
  return avx2_enabled();
#else
  return false;
#endif
}

// torch_imgeom.lm.SolverOptions, in this order (refine/pose.py passes them).
struct Options {
  int64_t max_iterations;
  double function_tolerance, gradient_tolerance, parameter_tolerance;
  double initial_radius, max_radius, min_radius, min_relative_decrease, min_diagonal, max_diagonal;
};

// Cost, J^T J and J^T r of one camera at pose x (omega, t), in A; cost is nan when a kept point
// is at depth <= 0 (the Python path's nan residual), infinite or nan when a residual is.
// masked_behind: a point of the mask (weights aside) is at depth <= 0 (refine_pose's start test).
template <typename T, typename A>
struct Linearization {
  A cost;
  A JtJ[36];
  A g[6];
  bool masked_behind;
  bool finite() const {
    if (!std::isfinite(cost)) return false;
    for (int i = 0; i < 36; ++i)
      if (!std::isfinite(JtJ[i])) return false;
    for (int i = 0; i < 6; ++i)
      if (!std::isfinite(g[i])) return false;
    return true;
  }
};

// The camera's frame at pose (omega, t), as the lanes take it: R(omega), J_l(omega) and t, in
// double whatever T (the lanes' sums are double: a float32 R would cost float32 poses 8x the
// error of rounding their data).
template <typename T>
void pose_frame(const T* pose, double* R, double* Jl, double* t) {
  double p[6];
  for (int i = 0; i < 6; ++i) p[i] = double(pose[i]);
  const Rodrigues<double> k = rodrigues(p, false);
  rotation_matrix_with(k, p, R);
  left_jacobian_with(k, p, Jl);
  for (int i = 0; i < 3; ++i) t[i] = p[3 + i];
}

template <typename T>
struct Camera {
  using A = at::acc_type<T, false>;
  const T* X;     // (N, 3)
  const T* obs;   // (N, 2)
  const T* keep;  // (N,) weight of a point, 0 drops it
  const bool* mask;  // (N,) or null: which points count for "behind"
  int64_t N;
  int loss;
  A scale;

  Linearization<T, A> evaluate(const T* pose) const {
    double Rd[9], Jld[9], td[3];
    pose_frame(pose, Rd, Jld, td);
    refine::Sums S;
    if (use_avx2())
      avx2::evaluate_lanes(Rd, Jld, td, X, obs, keep, mask, N, loss, double(scale), S);
    else
      generic::evaluate_lanes(Rd, Jld, td, X, obs, keep, mask, N, loss, double(scale), S);
    Linearization<T, A> L{};
    L.cost = S.cost;
    for (int a = 0; a < 6; ++a) L.g[a] = S.g[a];
    for (int a = 0, e = 0; a < 6; ++a)
      for (int b = 0; b <= a; ++b, ++e) L.JtJ[a * 6 + b] = L.JtJ[b * 6 + a] = S.JtJ[e];
    L.masked_behind = S.masked_behind;
    if (S.behind) L.cost = std::numeric_limits<A>::quiet_NaN();
    return L;
  }
};

// One camera's solve, as _Minimizer.run does it for one row of the batch. SKIPPED: a point of
// the mask is behind the camera at the start and the mask keeps 3 points or more (refine_pose
// reports it as POINTS_BEHIND_CAMERA).
template <typename T>
void solve_camera(const Camera<T>& cam, const Options& o, T* x, T& initial_cost, T& final_cost, int64_t& iterations,
                  int64_t& status) {
  using A = typename Camera<T>::A;
  int64_t kept = 0, masked = 0;
  for (int64_t i = 0; i < cam.N; ++i) {
    kept += cam.keep[i] != T(0) ? 2 : 0;
    masked += cam.mask ? cam.mask[i] : 1;
  }
  Linearization<T, A> here = cam.evaluate(x);
  const bool skip = here.masked_behind && masked >= 3;
  initial_cost = static_cast<T>(here.cost);
  iterations = 0;
  status = RUNNING;
  auto max_abs_g = [](const Linearization<T, A>& L) {
    A m = 0;
    for (int a = 0; a < 6; ++a) m = std::max(m, std::abs(L.g[a]));
    return m;
  };
  if (kept < 6) status = TOO_FEW_RESIDUALS;
  if (status == RUNNING && !here.finite()) status = NUMERICAL_FAILURE;
  if (skip) status = SKIPPED;
  if (status == RUNNING && max_abs_g(here) <= A(o.gradient_tolerance)) status = GRADIENT_TOLERANCE;
  A radius = A(o.initial_radius), decrease_factor = A(2);
  for (int64_t it = 0; it < o.max_iterations && status == RUNNING; ++it) {
    // compute the step: (J^T J + D^2) dx = -g
    A M[36], minus_g[6], step[6];
    std::copy(here.JtJ, here.JtJ + 36, M);
    for (int a = 0; a < 6; ++a) {
      M[a * 6 + a] += std::min(std::max(here.JtJ[a * 6 + a], A(o.min_diagonal)), A(o.max_diagonal)) / radius;
      minus_g[a] = -here.g[a];
    }
    bool valid = cholesky_solve<6>(M, minus_g, 6, step);
    for (int a = 0; a < 6 && valid; ++a) valid = std::isfinite(step[a]);
    if (!valid) std::fill(step, step + 6, A(0));
    T candidate[6];
    for (int a = 0; a < 6; ++a) candidate[a] = static_cast<T>(A(x[a]) + step[a]);
    // evaluate and judge it
    const Linearization<T, A> trial = cam.evaluate(candidate);
    const A inf = std::numeric_limits<A>::infinity();
    const A trial_cost = valid && std::isfinite(trial.cost) ? trial.cost : inf;
    A gs = 0, sAs = 0, step_sq = 0, x_sq = 0;
    for (int a = 0; a < 6; ++a) {
      A As = 0;
      for (int b = 0; b < 6; ++b) As += here.JtJ[a * 6 + b] * step[b];
      gs += here.g[a] * step[a];
      sAs += step[a] * As;
      step_sq += step[a] * step[a];
      x_sq += A(x[a]) * A(x[a]);
    }
    const A model_decrease = -(gs + A(0.5) * sAs);
    const A decrease = here.cost - trial_cost;
    const A quality = decrease / model_decrease;
    const bool success = valid && model_decrease > 0 && quality > A(o.min_relative_decrease);
    const bool finite = std::isfinite(trial_cost);
    const bool small_step = valid && finite &&
                            std::sqrt(step_sq) <= A(o.parameter_tolerance) * (std::sqrt(x_sq) + A(o.parameter_tolerance));
    const bool small_change = finite && std::abs(decrease) <= A(o.function_tolerance) * here.cost;
    bool accept = success || ((small_step || small_change) && trial_cost <= here.cost);
    const bool broken = accept && !trial.finite();
    accept = accept && !broken;
    // the LM strategy: radius and decrease factor
    if (success && !broken) {
      const A c = A(2) * quality - A(1);
      radius = std::min(A(o.max_radius), radius / std::max(A(1) / A(3), A(1) - c * c * c));
      decrease_factor = A(2);
    } else {
      radius = radius / decrease_factor;
      decrease_factor *= A(2);
    }
    if (accept) {
      std::copy(candidate, candidate + 6, x);
      here = trial;
    }
    ++iterations;
    // the earliest of Ceres's tests that holds wins; a numerical failure before all
    const bool shrunk = radius <= A(o.min_radius);
    if (broken) status = NUMERICAL_FAILURE;
    else if (small_step) status = PARAMETER_TOLERANCE;
    else if (small_change) status = FUNCTION_TOLERANCE;
    else if (accept && max_abs_g(here) <= A(o.gradient_tolerance)) status = GRADIENT_TOLERANCE;
    else if (shrunk && !finite) status = NUMERICAL_FAILURE;
    else if (shrunk) status = MIN_TRUST_REGION_RADIUS;
    else if (iterations >= o.max_iterations) status = MAX_ITERATIONS;
  }
  if (status == RUNNING) status = MAX_ITERATIONS;
  final_cost = static_cast<T>(here.cost);
}

void check(bool ok, const std::string& message, const char* op = "refine_pose_lm") {
  TORCH_CHECK_VALUE(ok, op, ": ", message);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> refine_pose_lm(
    const at::Tensor& x0, const at::Tensor& X, const at::Tensor& obs, const at::Tensor& keep, const at::Tensor& mask,
    int64_t loss, double loss_scale, at::ArrayRef<double> options) {
  check(x0.dim() == 2 && x0.size(1) == 6, "argument 'x0' must have shape (B, 6), got " + fmt_shape(x0.sizes()));
  const int64_t B = x0.size(0);
  check(X.dim() == 3 && X.size(0) == B && X.size(2) == 3,
        "argument 'X' must have shape (" + std::to_string(B) + ", N, 3), got " + fmt_shape(X.sizes()));
  const int64_t N = X.size(1);
  const std::string bn = "(" + std::to_string(B) + ", " + std::to_string(N);
  check(obs.dim() == 3 && obs.size(0) == B && obs.size(1) == N && obs.size(2) == 2,
        "argument 'x' must have shape " + bn + ", 2), got " + fmt_shape(obs.sizes()));
  check(keep.dim() == 2 && keep.size(0) == B && keep.size(1) == N,
        "argument 'keep' must have shape " + bn + "), got " + fmt_shape(keep.sizes()));
  check(mask.numel() == 0 || (mask.dim() == 2 && mask.size(0) == B && mask.size(1) == N),
        "argument 'mask' must have shape " + bn + ") or be empty, got " + fmt_shape(mask.sizes()));
  check(options.size() == 10, "'options' must have 10 entries, got " + std::to_string(options.size()));
  check(loss >= 0 && loss <= 2, "'loss' must be 0 (trivial), 1 (huber) or 2 (cauchy), got " + std::to_string(loss));
  check(loss_scale > 0, "'loss_scale' must be positive");
  TORCH_CHECK_TYPE(x0.scalar_type() == at::kFloat || x0.scalar_type() == at::kDouble,
                   "refine_pose_lm: argument 'x0' must be float32 or float64, got ", x0.scalar_type());
  for (const at::Tensor* t : {&X, &obs, &keep})
    TORCH_CHECK_TYPE(t->scalar_type() == x0.scalar_type(), "refine_pose_lm: arguments must share one dtype");
  TORCH_CHECK_TYPE(mask.numel() == 0 || mask.scalar_type() == at::kBool, "refine_pose_lm: 'mask' must be bool");
  for (const at::Tensor* t : {&x0, &X, &obs, &keep, &mask})
    TORCH_CHECK(t->device().is_cpu(), "refine_pose_lm: tensors must be on the CPU, got ", t->device());
  const Options o{static_cast<int64_t>(options[0]), options[1], options[2], options[3], options[4],
                  options[5],                       options[6], options[7], options[8], options[9]};
  at::Tensor x = x0.contiguous().clone();
  const at::Tensor Xc = X.contiguous(), oc = obs.contiguous(), kc = keep.contiguous();
  const at::Tensor mc = mask.contiguous();
  at::Tensor initial = at::empty({B}, x0.options()), final_cost = at::empty({B}, x0.options());
  at::Tensor iterations = at::empty({B}, x0.options().dtype(at::kLong)), status = at::empty_like(iterations);
  AT_DISPATCH_FLOATING_TYPES(x0.scalar_type(), "refine_pose_lm", [&] {
    using T = scalar_t;
    T* xp = x.mutable_data_ptr<T>();
    const T *Xp = Xc.const_data_ptr<T>(), *op = oc.const_data_ptr<T>(), *kp = kc.const_data_ptr<T>();
    const bool* mp = mc.numel() ? mc.const_data_ptr<bool>() : nullptr;
    T *ip = initial.mutable_data_ptr<T>(), *fp = final_cost.mutable_data_ptr<T>();
    int64_t *itp = iterations.mutable_data_ptr<int64_t>(), *stp = status.mutable_data_ptr<int64_t>();
    ::imgeom::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        const Camera<T> cam{Xp + b * N * 3, op + b * N * 2, kp + b * N, mp ? mp + b * N : nullptr,
                            N, static_cast<int>(loss), static_cast<typename Camera<T>::A>(loss_scale)};
        solve_camera(cam, o, xp + 6 * b, ip[b], fp[b], itp[b], stp[b]);
      }
    });
  });
  return {x, initial, final_cost, iterations, status};
}

// The cameras' data of the implicit backward's ops (as refine_pose_lm takes them) and the rows
// (index, the cameras the poses (K, 6) belong to); B and N.
std::pair<int64_t, int64_t> check_backward_inputs(const char* op, const at::Tensor& pose, const at::Tensor& index,
                                                  const at::Tensor& X, const at::Tensor& obs, const at::Tensor& keep,
                                                  int64_t loss, double loss_scale) {
  check(X.dim() == 3 && X.size(2) == 3, "argument 'X' must have shape (B, N, 3), got " + fmt_shape(X.sizes()), op);
  const int64_t B = X.size(0), N = X.size(1);
  const std::string bn = "(" + std::to_string(B) + ", " + std::to_string(N);
  check(obs.dim() == 3 && obs.size(0) == B && obs.size(1) == N && obs.size(2) == 2,
        "argument 'x' must have shape " + bn + ", 2), got " + fmt_shape(obs.sizes()), op);
  check(keep.dim() == 2 && keep.size(0) == B && keep.size(1) == N,
        "argument 'keep' must have shape " + bn + "), got " + fmt_shape(keep.sizes()), op);
  check(pose.dim() == 2 && pose.size(1) == 6, "argument 'pose' must have shape (K, 6), got " + fmt_shape(pose.sizes()), op);
  check(index.dim() == 1 && index.size(0) == pose.size(0),
        "argument 'index' must have shape (" + std::to_string(pose.size(0)) + ",), got " + fmt_shape(index.sizes()), op);
  check(loss >= 0 && loss <= 2, "'loss' must be 0 (trivial), 1 (huber) or 2 (cauchy), got " + std::to_string(loss), op);
  check(loss_scale > 0, "'loss_scale' must be positive", op);
  TORCH_CHECK_TYPE(pose.scalar_type() == at::kFloat || pose.scalar_type() == at::kDouble, op,
                   ": argument 'pose' must be float32 or float64, got ", pose.scalar_type());
  for (const at::Tensor* t : {&X, &obs, &keep})
    TORCH_CHECK_TYPE(t->scalar_type() == pose.scalar_type(), op, ": arguments must share one dtype");
  TORCH_CHECK_TYPE(index.scalar_type() == at::kLong, op, ": argument 'index' must be int64, got ", index.scalar_type());
  for (const at::Tensor* t : {&pose, &index, &X, &obs, &keep})
    TORCH_CHECK(t->device().is_cpu(), op, ": tensors must be on the CPU, got ", t->device());
  if (index.numel()) {
    check(index.min().item<int64_t>() >= 0 && index.max().item<int64_t>() < B,
          "argument 'index' must hold cameras in [0, " + std::to_string(B) + ")", op);
  }
  return {B, N};
}

// refine_pose's implicit backward, forward half: cost (K,), gradient (K, 6) and full Hessian
// (K, 6, 6) of the cameras index at the poses, in [omega, t] (refine_loops.h's hessian_lanes).
std::tuple<at::Tensor, at::Tensor, at::Tensor> refine_pose_hessian(const at::Tensor& pose, const at::Tensor& index,
                                                                   const at::Tensor& X, const at::Tensor& obs,
                                                                   const at::Tensor& keep, int64_t loss,
                                                                   double loss_scale) {
  const auto [B, N] = check_backward_inputs("refine_pose_hessian", pose, index, X, obs, keep, loss, loss_scale);
  (void)B;
  const int64_t K = pose.size(0);
  const at::Tensor pc = pose.contiguous(), ic = index.contiguous(), Xc = X.contiguous(), oc = obs.contiguous(),
                   kc = keep.contiguous();
  at::Tensor cost = at::empty({K}, pose.options()), g = at::empty({K, 6}, pose.options()),
             H = at::empty({K, 6, 6}, pose.options());
  AT_DISPATCH_FLOATING_TYPES(pose.scalar_type(), "refine_pose_hessian", [&] {
    using T = scalar_t;
    const T *pp = pc.const_data_ptr<T>(), *Xp = Xc.const_data_ptr<T>(), *op = oc.const_data_ptr<T>(),
            *kp = kc.const_data_ptr<T>();
    const int64_t* ip = ic.const_data_ptr<int64_t>();
    T *cp = cost.mutable_data_ptr<T>(), *gp = g.mutable_data_ptr<T>(), *Hp = H.mutable_data_ptr<T>();
    ::imgeom::parallel_for(0, K, 1, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t b = ip[k];
        double R[9], Jl[9], t[3], c, gd[6], Hd[36];
        pose_frame(pp + 6 * k, R, Jl, t);
        if (use_avx2())
          avx2::hessian_lanes(R, Jl, t, Xp + b * N * 3, op + b * N * 2, kp + b * N, N, int(loss), loss_scale, c, gd, Hd);
        else
          generic::hessian_lanes(R, Jl, t, Xp + b * N * 3, op + b * N * 2, kp + b * N, N, int(loss), loss_scale, c, gd,
                                 Hd);
        cp[k] = T(c);
        for (int j = 0; j < 6; ++j) gp[6 * k + j] = T(gd[j]);
        for (int j = 0; j < 36; ++j) Hp[36 * k + j] = T(Hd[j]);
      }
    });
  });
  return {cost, g, H};
}

// refine_pose's implicit backward: the gradients in X (B, N, 3), x (B, N, 2) and keep (B, N) of
// sum_k (-lam_k . g_k + c_bar_k F_k) over the cameras index at the poses (zero in the other
// cameras' rows), and each camera's gradient in the loss scale (K,) (refine_loops.h's
// pullback_lanes). index holds each camera once.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> refine_pose_pullback(
    const at::Tensor& pose, const at::Tensor& index, const at::Tensor& X, const at::Tensor& obs, const at::Tensor& keep,
    int64_t loss, double loss_scale, const at::Tensor& lam, const at::Tensor& cost_bar) {
  const char* name = "refine_pose_pullback";
  const auto [B, N] = check_backward_inputs(name, pose, index, X, obs, keep, loss, loss_scale);
  const int64_t K = pose.size(0);
  check(lam.dim() == 2 && lam.size(0) == K && lam.size(1) == 6,
        "argument 'lam' must have shape (" + std::to_string(K) + ", 6), got " + fmt_shape(lam.sizes()), name);
  check(cost_bar.dim() == 1 && cost_bar.size(0) == K,
        "argument 'cost_bar' must have shape (" + std::to_string(K) + ",), got " + fmt_shape(cost_bar.sizes()), name);
  for (const at::Tensor* t : {&lam, &cost_bar}) {
    TORCH_CHECK_TYPE(t->scalar_type() == pose.scalar_type(), name, ": arguments must share one dtype");
    TORCH_CHECK(t->device().is_cpu(), name, ": tensors must be on the CPU, got ", t->device());
  }
  const at::Tensor pc = pose.contiguous(), ic = index.contiguous(), Xc = X.contiguous(), oc = obs.contiguous(),
                   kc = keep.contiguous(), lc = lam.contiguous(), bc = cost_bar.contiguous();
  // Written once each: the cameras of index by the kernel, the others zeroed (zeros_like first
  // would write everything twice: a third of the backward's time at B = 10,000).
  at::Tensor X_bar = at::empty_like(Xc), obs_bar = at::empty_like(oc), keep_bar = at::empty_like(kc),
             scale_bar = at::empty({K}, pose.options());
  std::vector<char> covered(B, 0);
  {
    const int64_t* ip = ic.const_data_ptr<int64_t>();
    for (int64_t k = 0; k < K; ++k) {
      check(!covered[ip[k]], "argument 'index' must hold each camera once, got " + std::to_string(ip[k]) + " twice", name);
      covered[ip[k]] = 1;
    }
  }
  AT_DISPATCH_FLOATING_TYPES(pose.scalar_type(), "refine_pose_pullback", [&] {
    using T = scalar_t;
    const T *pp = pc.const_data_ptr<T>(), *Xp = Xc.const_data_ptr<T>(), *op = oc.const_data_ptr<T>(),
            *kp = kc.const_data_ptr<T>(), *lp = lc.const_data_ptr<T>(), *bp = bc.const_data_ptr<T>();
    const int64_t* ip = ic.const_data_ptr<int64_t>();
    T *Xb = X_bar.mutable_data_ptr<T>(), *ob = obs_bar.mutable_data_ptr<T>(), *kb = keep_bar.mutable_data_ptr<T>(),
      *sb = scale_bar.mutable_data_ptr<T>();
    if (K < B)
      ::imgeom::parallel_for(0, B, 64, [&](int64_t b0, int64_t b1) {
        for (int64_t b = b0; b < b1; ++b)
          if (!covered[b]) {
            std::fill(Xb + b * N * 3, Xb + (b + 1) * N * 3, T(0));
            std::fill(ob + b * N * 2, ob + (b + 1) * N * 2, T(0));
            std::fill(kb + b * N, kb + (b + 1) * N, T(0));
          }
      });
    ::imgeom::parallel_for(0, K, 1, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t b = ip[k];
        double R[9], Jl[9], t[3], mu[6];
        pose_frame(pp + 6 * k, R, Jl, t);
        const T* l = lp + 6 * k;  // mu = (J_l lam_omega, lam_t): the multipliers in the left perturbation
        for (int i = 0; i < 3; ++i)
          mu[i] = Jl[3 * i] * double(l[0]) + Jl[3 * i + 1] * double(l[1]) + Jl[3 * i + 2] * double(l[2]);
        for (int i = 3; i < 6; ++i) mu[i] = double(l[i]);
        const auto run = use_avx2() ? avx2::pullback_lanes<T> : generic::pullback_lanes<T>;
        sb[k] = T(run(R, t, mu, double(bp[k]), Xp + b * N * 3, op + b * N * 2, kp + b * N, N, int(loss), loss_scale,
                      Xb + b * N * 3, ob + b * N * 2, kb + b * N));
      }
    });
  });
  return {X_bar, obs_bar, keep_bar, scale_bar};
}

}  // namespace
}  // namespace imgeom

TORCH_LIBRARY_FRAGMENT(torch_imgeom, m) {
  m.def(
      "refine_pose_lm(Tensor x0, Tensor X, Tensor x, Tensor keep, Tensor mask, int loss, "
      "float loss_scale, float[] options) -> (Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "refine_pose_hessian(Tensor pose, Tensor index, Tensor X, Tensor x, Tensor keep, int loss, float loss_scale) "
      "-> (Tensor, Tensor, Tensor)");
  m.def(
      "refine_pose_pullback(Tensor pose, Tensor index, Tensor X, Tensor x, Tensor keep, int loss, float loss_scale, "
      "Tensor lam, Tensor cost_bar) -> (Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) {
  m.impl("refine_pose_lm", &imgeom::refine_pose_lm);
  m.impl("refine_pose_hessian", &imgeom::refine_pose_hessian);
  m.impl("refine_pose_pullback", &imgeom::refine_pose_pullback);
}
