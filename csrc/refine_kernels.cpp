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
#include "imgeom_parallel.h"
#include "imgeom_sleef.h"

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
  SKIPPED = 9,
};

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
    const Rodrigues<T> k = rodrigues(pose, false);
    T R[9], Jl[9];
    rotation_matrix_with(k, pose, R);
    left_jacobian_with(k, pose, Jl);
    double Rd[9], Jld[9], td[3];
    for (int i = 0; i < 9; ++i) {
      Rd[i] = double(R[i]);
      Jld[i] = double(Jl[i]);
    }
    for (int i = 0; i < 3; ++i) td[i] = double(pose[3 + i]);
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

// Solve (M) x = rhs for symmetric positive definite 6x6 M by Cholesky; false if not SPD.
template <typename A>
bool cholesky_solve6(const A* M, const A* rhs, A* x) {
  A L[36] = {};
  for (int i = 0; i < 6; ++i)
    for (int j = 0; j <= i; ++j) {
      A s = M[i * 6 + j];
      for (int p = 0; p < j; ++p) s -= L[i * 6 + p] * L[j * 6 + p];
      if (i == j) {
        if (!(s > A(0))) return false;
        L[i * 6 + i] = std::sqrt(s);
      } else {
        L[i * 6 + j] = s / L[j * 6 + j];
      }
    }
  A y[6];
  for (int i = 0; i < 6; ++i) {
    A s = rhs[i];
    for (int p = 0; p < i; ++p) s -= L[i * 6 + p] * y[p];
    y[i] = s / L[i * 6 + i];
  }
  for (int i = 5; i >= 0; --i) {
    A s = y[i];
    for (int p = i + 1; p < 6; ++p) s -= L[p * 6 + i] * x[p];
    x[i] = s / L[i * 6 + i];
  }
  return true;
}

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
    bool valid = cholesky_solve6(M, minus_g, step);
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

void check(bool ok, const std::string& message) { TORCH_CHECK_VALUE(ok, "refine_pose_lm: ", message); }

std::string shape_of(const at::Tensor& t) {
  std::string s = "(";
  for (int64_t d = 0; d < t.dim(); ++d) s += (d ? ", " : "") + std::to_string(t.size(d));
  return s + (t.dim() == 1 ? ",)" : ")");
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> refine_pose_lm(
    const at::Tensor& x0, const at::Tensor& X, const at::Tensor& obs, const at::Tensor& keep, const at::Tensor& mask,
    int64_t loss, double loss_scale, at::ArrayRef<double> options) {
  check(x0.dim() == 2 && x0.size(1) == 6, "argument 'x0' must have shape (B, 6), got " + shape_of(x0));
  const int64_t B = x0.size(0);
  check(X.dim() == 3 && X.size(0) == B && X.size(2) == 3,
        "argument 'X' must have shape (" + std::to_string(B) + ", N, 3), got " + shape_of(X));
  const int64_t N = X.size(1);
  const std::string bn = "(" + std::to_string(B) + ", " + std::to_string(N);
  check(obs.dim() == 3 && obs.size(0) == B && obs.size(1) == N && obs.size(2) == 2,
        "argument 'x' must have shape " + bn + ", 2), got " + shape_of(obs));
  check(keep.dim() == 2 && keep.size(0) == B && keep.size(1) == N,
        "argument 'keep' must have shape " + bn + "), got " + shape_of(keep));
  check(mask.numel() == 0 || (mask.dim() == 2 && mask.size(0) == B && mask.size(1) == N),
        "argument 'mask' must have shape " + bn + ") or be empty, got " + shape_of(mask));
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

}  // namespace
}  // namespace imgeom

TORCH_LIBRARY_FRAGMENT(torch_imgeom, m) {
  m.def(
      "refine_pose_lm(Tensor x0, Tensor X, Tensor x, Tensor keep, Tensor mask, int loss, "
      "float loss_scale, float[] options) -> (Tensor, Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) { m.impl("refine_pose_lm", &imgeom::refine_pose_lm); }
