// Bundle adjustment's whole trust-region loop in C++: torch_imgeom/ba/minimizer.py's
// TrustRegionMinimizer (Ceres's trust_region_minimizer.cc), step by named step, for one process,
// the dense or iterative Schur solver (linear.py's DenseSchur, IterativeSchur) and cameras whose
// every free column is its own unknown. The Python loop is its tested twin
// (tests/test_ba_cpp_loop.py): same steps, same tests, same statuses.
//
// Why: on small problems the Python loop spends its time between kernels (dubrovnik-3-7: hundreds
// of tensor ops of 10-50 us per solve). Here the per-observation work (residuals, the loss's
// corrector, the costs) is plain loops, the kernels are called as C++ functions (ba_kernels.h)
// and the projection is the camera model's own C++ op, reached through the dispatcher's CPU
// kernel.
//
// Sums over observations are in double, per chunk of observations and then in chunk order
// (deterministic for a thread count), and rounded to the problem's dtype as the Python loop's
// torch sums are.
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/native/BatchLinearAlgebra.h>
#include <torch/library.h>

#include "ba_kernels.h"
#include "ba_projections.h"
#include "imgeom_math.h"
#include "imgeom_parallel.h"
#include "imgeom_shapes.h"
#include "lm_cholesky.h"
#include "lm_status.h"

#if defined(_OPENMP)
#include <omp.h>
#endif

#include <algorithm>
#include <array>
#include <chrono>
#include <initializer_list>
#include <cmath>
#include <limits>
#include <optional>
#include <string>
#include <tuple>
#include <vector>

namespace imgeom {
namespace ba {
namespace {

using at::Tensor;

// torch_imgeom.ba.minimizer.Reason: why the loop stopped, for its message (formatted in Python)
enum : int64_t {
  START_NOT_FINITE = 1,
  PARAMETER_STEP = 2,
  FUNCTION_CHANGE = 3,
  ACCEPTED_NOT_FINITE = 4,
  INVALID_STEPS = 5,
  ITERATIONS = 6,
  GRADIENT = 7,
  SHRANK_ON_NON_FINITE = 8,
  RADIUS = 9,
};

// The options ba_minimize takes, in this order (torch_imgeom/ba/minimizer.py's _CPP_OPTIONS).
struct Options {
  int64_t max_iterations;
  double function_tolerance, gradient_tolerance, parameter_tolerance;
  double initial_radius, max_radius, min_radius, min_relative_decrease, min_diagonal, max_diagonal;
  bool jacobi_scaling;
  int64_t max_consecutive_invalid_steps, max_linear_solver_iterations;
  double eta;
  int64_t residual_reset_period;
};

// The columns of one history row (IterationSummary's fields, in its order).
constexpr int kHistoryColumns = 10;

using ValueOp = c10::TypedOperatorHandle<Tensor(const Tensor&, const Tensor&)>;
using JacobiansOp = c10::TypedOperatorHandle<std::tuple<Tensor, Tensor, Tensor>(const Tensor&, const Tensor&)>;

// torch_imgeom.lm.Loss.rho in T: the scale's products rounded to T first, as torch rounds a
// Python scalar in an op with a T tensor.
template <typename T>
struct Loss {
  int kind;  // 0 trivial, 1 huber, 2 cauchy
  T a, a2, two_a;
  void operator()(T s, T& rho, T& drho) const {
    if (kind == 1) {
      const bool inside = s <= a2;
      const T root = std::sqrt(inside ? a2 : s);
      rho = inside ? s : two_a * root - a2;
      drho = inside ? T(1) : a / root;
    } else if (kind == 2) {
      const T ratio = s / a2;
      rho = a2 * std::log1p(ratio);
      drho = T(1) / (T(1) + ratio);
    } else {
      rho = s;
      drho = T(1);
    }
  }
};

inline double finite_or_inf(double v) { return std::isfinite(v) ? v : std::numeric_limits<double>::infinity(); }

// The reduced camera systems up to this size are factored here, above it by LAPACK: a small
// one's LAPACK calls cost more than its arithmetic (dubrovnik-3-7, n = 12: measured when that
// path was cholesky_ex and two solve_triangular with their views; the direct potrf/trsm calls
// that replaced them are not timed against this one at small n).
constexpr int64_t kSmallSystem = 64;

// Deterministic parallel sums over [0, n): f(i, sums) adds into K doubles, per chunk of at least
// 1024 observations (a chunk's sum costs little next to waking a thread), chunks summed in order.
template <int K, typename F>
std::array<double, K> chunked_sums(int64_t n, const F& f) {
  const ::imgeom::Chunks ch(n, 1024);
  std::vector<std::array<double, K>> part(ch.count);
  ::imgeom::parallel_for(0, ch.count, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      std::array<double, K> acc{};
      for (int64_t i = ch.begin(c); i < ch.end(c); ++i) f(i, acc);
      part[c] = acc;
    }
  });
  std::array<double, K> total{};
  for (const auto& p : part)
    for (int k = 0; k < K; ++k) total[k] += p[k];
  return total;
}

struct Linearization {
  double cost = 0;  // of the active observations
  Tensor r, Jc, Jp;  // corrected by the loss; Jc (O, 2, nc): the tangent's columns; scaled in place
};

// What scaling a Linearization's columns found.
struct Scaling {
  ColumnSums sums;  // the scaled columns' squared norms (Cf, nc), (Nf, 3), and the gradient
  double gradient_max_norm = 0;
  bool finite = false;
};

// Observations per projection call. The cameras and points gathered for a call and the op's
// outputs (its Jacobian has every camera column) exist for one block at a time: made for all
// observations at once they were 416 bytes per observation in float64, 830 MB at 2M.
constexpr int64_t kProjectionBlock = 16384;

// The largest camera row of a registered projection (ba_projections.h): 6 + 16 for COLMAP's
// RAD_TAN_THIN_PRISM_FISHEYE.
constexpr int64_t kMaxCameraRow = 32;

// The functions of ba_minimize's projection, one observation at a time, where they pay: up to
// kDirectProjectionMax observations, for a registered op of this camera row. Above, the op's lane
// loops (several observations at a time, vector sines) win. Measured on synthetic problems, whole
// ba_minimize calls, 1 thread: 728 observations 1.50 ms direct against 2.14 ms by the op, 1638
// observations 6.07 against 3.02; dubrovnik-3-7 (19) 170 us against 251.
constexpr int64_t kDirectProjectionMax = 1024;
template <typename T>
const PointProjection<T>* direct_projection(const std::string& op, int64_t O, int64_t P) {
  if (O > kDirectProjectionMax) return nullptr;
  const ProjectionFunctions* f = find_projection_functions(op);
  if (f == nullptr || f->P != P || P > kMaxCameraRow) return nullptr;
  return &f->template of<T>();
}

// Evaluator of minimizer.py: residuals, costs, Jacobians and Plus of the free parameters.
template <typename T>
struct Evaluator {
  ValueOp value;
  JacobiansOp jacobians;
  Tensor camera_index, point_index, observations, obs_camera, point_order, point_offsets;
  const bool* active;
  const int64_t *free_cameras, *free_points;
  int64_t O, Cf, Nf, P, nc;
  Loss<T> loss;
  // Reused from call to call (reuse) on a small problem (kept_buffers): the gathered cameras and
  // points of a block, the predictions. On a large one they go after each use, as before (peak
  // memory: kept, they measured about 35 more bytes per observation at the peak).
  mutable Tensor gathered_cameras, gathered_points, prediction;
  // The model's projection one observation at a time (ba_projections.h), on a small problem
  // (direct_projection decides), or null: the ops above, block by block.
  const PointProjection<T>* direct = nullptr;

  bool kept_buffers() const { return O <= kProjectionBlock; }
  void release_buffers() const {
    if (kept_buffers()) return;
    gathered_cameras.reset();
    gathered_points.reset();
    prediction.reset();
  }

  // The camera and the point of observations [b0, b1): a plain gather (index_select's dispatch and
  // checks were a tenth of a small solve; the indices are checked once, by ba_minimize)
  std::pair<const Tensor&, const Tensor&> observed(const Tensor& cameras, const Tensor& points, int64_t b0,
                                                    int64_t b1) const {
    const int64_t n = b1 - b0;
    reuse(gathered_cameras, {n, P}, cameras.options());
    reuse(gathered_points, {n, 3}, points.options());
    const Tensor &c = gathered_cameras, &p = gathered_points;
    const T *cs = cameras.const_data_ptr<T>(), *ps = points.const_data_ptr<T>();
    T *cd = c.mutable_data_ptr<T>(), *pd = p.mutable_data_ptr<T>();
    const int64_t *ci = camera_index.const_data_ptr<int64_t>() + b0, *pi = point_index.const_data_ptr<int64_t>() + b0;
    ::imgeom::parallel_for(0, n, 4096, [&](int64_t o0, int64_t o1) {
      for (int64_t o = o0; o < o1; ++o) {
        std::copy(cs + ci[o] * P, cs + (ci[o] + 1) * P, cd + o * P);
        std::copy(ps + pi[o] * 3, ps + (pi[o] + 1) * 3, pd + o * 3);
      }
    });
    return {c, p};
  }

  // f(o, camera, X) for every observation o, its camera's and point's rows read in place. On this
  // thread: the direct path has at most kDirectProjectionMax observations, less work than a chunk.
  template <typename F>
  void each_observation(const Tensor& cameras, const Tensor& points, const F& f) const {
    const T *cs = cameras.const_data_ptr<T>(), *ps = points.const_data_ptr<T>();
    const int64_t *ci = camera_index.const_data_ptr<int64_t>(), *pi = point_index.const_data_ptr<int64_t>();
    for (int64_t o = 0; o < O; ++o) f(o, cs + ci[o] * P, ps + pi[o] * 3);
  }

  // f(b0, b1) for each block of kProjectionBlock observations, in order.
  template <typename F>
  void by_block(F&& f) const {
    for (int64_t b0 = 0; b0 < O; b0 += kProjectionBlock) f(b0, std::min(O, b0 + kProjectionBlock));
  }

  // A projection op's value for n observations: (n, 2) of the cameras' dtype, or an error naming
  // what it returned.
  void check_prediction(const Tensor& pred, int64_t n, const Tensor& cameras) const {
    TORCH_CHECK_VALUE(pred.dim() == 2 && pred.size(0) == n && pred.size(1) == 2, "ba_minimize: the projection returned ",
                      pred.sizes(), ", expected (", n, ", 2)");
    TORCH_CHECK_TYPE(pred.scalar_type() == cameras.scalar_type(), "ba_minimize: the projection returned ",
                     pred.scalar_type(), ", expected the cameras' ", cameras.scalar_type());
  }

  // The residual of observation o from its prediction, its squared norm, and its cost.
  void residual(const T* pred, const T* obs, int64_t o, T& r0, T& r1, T& s) const {
    r0 = pred[2 * o] - obs[2 * o];
    r1 = pred[2 * o + 1] - obs[2 * o + 1];
    s = r0 * r0 + r1 * r1;
  }

  // (active cost, total cost), each inf where not finite
  std::pair<double, double> cost(const Tensor& cameras, const Tensor& points) const {
    reuse(prediction, {O, 2}, cameras.options());
    const Tensor& pred = prediction;
    if (direct) {
      T* pd = pred.mutable_data_ptr<T>();
      each_observation(cameras, points, [&](int64_t o, const T* camera, const T* X) {
        direct->value(camera, X, pd + 2 * o);
      });
    } else {
      by_block([&](int64_t b0, int64_t b1) {
        const auto [c, p] = observed(cameras, points, b0, b1);
        const Tensor v = value.redispatch(c10::DispatchKeySet(c10::DispatchKey::CPU), c, p).contiguous();
        check_prediction(v, b1 - b0, cameras);
        std::copy_n(v.const_data_ptr<T>(), 2 * (b1 - b0), pred.mutable_data_ptr<T>() + 2 * b0);
      });
    }
    const T *pp = pred.const_data_ptr<T>(), *op = observations.const_data_ptr<T>();
    const auto sums = chunked_sums<2>(O, [&](int64_t o, std::array<double, 2>& acc) {
      T r0, r1, s, rho, drho;
      residual(pp, op, o, r0, r1, s);
      if (loss.kind == 0) rho = s;
      else loss(s, rho, drho);
      const double cost = double(T(0.5) * rho);
      acc[1] += cost;
      if (active[o]) acc[0] += cost;
    });
    release_buffers();
    return {finite_or_inf(double(T(sums[0]))), finite_or_inf(double(T(sums[1])))};
  }

  // The projection's prediction (O, 2) into `prediction`, and J_camera's tangent columns and
  // J_point of every observation into L.Jc (O, 2, nc) and L.Jp (O, 2, 3), block by block.
  void project_with_jacobians(const Tensor& cameras, const Tensor& points, Linearization& L) const {
    reuse(prediction, {O, 2}, cameras.options());
    reuse(L.Jc, {O, 2, nc}, cameras.options());
    reuse(L.Jp, {O, 2, 3}, cameras.options());
    const Tensor& pred = prediction;
    T *pd = pred.mutable_data_ptr<T>(), *Jc = L.Jc.template mutable_data_ptr<T>(),
      *Jp = L.Jp.template mutable_data_ptr<T>();
    if (direct) {
      each_observation(cameras, points, [&](int64_t o, const T* camera, const T* X) {
        T J[2 * kMaxCameraRow];
        direct->jacobians(camera, X, pd + 2 * o, J, Jp + 6 * o);
        std::copy_n(J, nc, Jc + o * 2 * nc);  // the tangent's columns of each row
        std::copy_n(J + P, nc, Jc + o * 2 * nc + nc);
      });
      return;
    }
    by_block([&](int64_t b0, int64_t b1) {
      const int64_t n = b1 - b0;
      const auto [c, p] = observed(cameras, points, b0, b1);
      auto [pred_out, J_out, Jp_out] = jacobians.redispatch(c10::DispatchKeySet(c10::DispatchKey::CPU), c, p);
      TORCH_CHECK(J_out.dim() == 3 && J_out.size(0) == n && J_out.size(1) == 2 && J_out.size(2) == P &&
                      Jp_out.dim() == 3 && Jp_out.size(0) == n && Jp_out.size(1) == 2 && Jp_out.size(2) == 3,
                  "ba_minimize: the projection's Jacobians have shapes ", J_out.sizes(), " and ", Jp_out.sizes(),
                  ", expected (", n, ", 2, ", P, ") and (", n, ", 2, 3)");
      const Tensor v = pred_out.contiguous(), Jfull = J_out.contiguous(), Jpb = Jp_out.contiguous();
      check_prediction(v, n, cameras);
      TORCH_CHECK_TYPE(Jfull.scalar_type() == cameras.scalar_type() && Jpb.scalar_type() == cameras.scalar_type(),
                       "ba_minimize: the projection's Jacobians are ", Jfull.scalar_type(), " and ", Jpb.scalar_type(),
                       ", expected the cameras' ", cameras.scalar_type());
      std::copy_n(v.const_data_ptr<T>(), 2 * n, pd + 2 * b0);
      std::copy_n(Jpb.const_data_ptr<T>(), 6 * n, Jp + 6 * b0);
      const T* J = Jfull.const_data_ptr<T>();
      ::imgeom::parallel_for(0, n, 4096, [&](int64_t o0, int64_t o1) {
        for (int64_t o = o0; o < o1; ++o) {
          const T* Jo = J + o * 2 * P;
          T* Jco = Jc + (b0 + o) * 2 * nc;
          std::copy_n(Jo, nc, Jco);
          std::copy_n(Jo + P, nc, Jco + nc);
        }
      });
    });
  }

  // Corrected residuals and Jacobians (Ceres's loss corrector) and the cost of the active ones,
  // into L (its tensors reused: nothing reads the old linearization once a step is accepted).
  void linearize(const Tensor& cameras, const Tensor& points, Linearization& L) const {
    project_with_jacobians(cameras, points, L);
    reuse(L.r, {O, 2}, cameras.options());
    const T* pp = prediction.const_data_ptr<T>();
    const T* op = observations.const_data_ptr<T>();
    T *r = L.r.template mutable_data_ptr<T>(), *Jc = L.Jc.template mutable_data_ptr<T>(),
      *Jp = L.Jp.template mutable_data_ptr<T>();
    const auto sums = chunked_sums<1>(O, [&](int64_t o, std::array<double, 1>& acc) {
      T r0, r1, s, rho, drho = T(1);
      residual(pp, op, o, r0, r1, s);
      if (loss.kind == 0) rho = s;
      else loss(s, rho, drho);
      if (active[o]) acc[0] += double(T(0.5) * rho);
      if (loss.kind == 0) {  // no corrector: the Python loop multiplies nothing either
        r[2 * o] = r0;
        r[2 * o + 1] = r1;
        return;
      }
      const T root = std::sqrt(drho);
      r[2 * o] = r0 * root;
      r[2 * o + 1] = r1 * root;
      T* Jco = Jc + o * 2 * nc;
      for (int64_t a = 0; a < 2 * nc; ++a) Jco[a] *= root;
      for (int q = 0; q < 6; ++q) Jp[6 * o + q] *= root;
    });
    L.cost = finite_or_inf(double(T(sums[0])));
    release_buffers();
  }

  // L's Jacobian columns scaled in place (camera_scale (Cf, nc), point_scale (Nf, 3)); their
  // squared norms and the gradient's max norm into out.
  void scale(Linearization& L, const Tensor& camera_scale, const Tensor& point_scale, Scaling& out) const {
    const bool finite = ::imgeom::ba::scale_in_place(L.Jc, L.Jp, L.r, obs_camera, point_order, point_offsets,
                                                     camera_scale, point_scale, out.sums);
    out.finite = finite && std::isfinite(L.cost);
    double m = 0;
    for (const Tensor* g : {&out.sums.camera_gradient, &out.sums.point_gradient}) {
      const T* gp = g->const_data_ptr<T>();
      for (int64_t i = 0; i < g->numel(); ++i) m = std::max(m, double(std::abs(gp[i])));
    }
    out.gradient_max_norm = m;
  }

  // x + delta on the free parameters (the tangent's columns of free cameras, free points), into
  // (c, p) (reused).
  void plus(const Tensor& cameras, const Tensor& points, const T* dc, const T* dp, Tensor& c, Tensor& p) const {
    reuse(c, cameras.sizes(), cameras.options());
    reuse(p, points.sizes(), points.options());
    std::copy_n(cameras.const_data_ptr<T>(), cameras.numel(), c.mutable_data_ptr<T>());
    std::copy_n(points.const_data_ptr<T>(), points.numel(), p.mutable_data_ptr<T>());
    T *cp = c.mutable_data_ptr<T>(), *pp = p.mutable_data_ptr<T>();
    for (int64_t k = 0; k < Cf; ++k)
      for (int64_t a = 0; a < nc; ++a) cp[free_cameras[k] * P + a] += dc[k * nc + a];
    for (int64_t k = 0; k < Nf; ++k)
      for (int q = 0; q < 3; ++q) pp[free_points[k] * 3 + q] += dp[3 * k + q];
  }

  // |x| over the free blocks (ambient: fixed intrinsics included), as Ceres
  double norm(const Tensor& cameras, const Tensor& points) const {
    const T *cp = cameras.const_data_ptr<T>(), *pp = points.const_data_ptr<T>();
    double cam = 0, pts = 0;
    for (int64_t k = 0; k < Cf; ++k)
      for (int64_t a = 0; a < P; ++a) cam += double(cp[free_cameras[k] * P + a]) * double(cp[free_cameras[k] * P + a]);
    for (int64_t k = 0; k < Nf; ++k)
      for (int q = 0; q < 3; ++q) pts += double(pp[free_points[k] * 3 + q]) * double(pp[free_points[k] * 3 + q]);
    return std::sqrt(double(T(cam)) + double(T(pts)));
  }
};

// The LM strategy (torch_imgeom.lm.LevenbergMarquardtStrategy) in T, as the Python loop keeps it.
template <typename T>
struct Strategy {
  T radius, decrease_factor = T(2);
  T max_radius;
  // into out (reused), of norms' shape
  void damping(const Tensor& norms, double lo, double hi, Tensor& out) const {
    reuse(out, norms.sizes(), norms.options());
    const T* n = norms.const_data_ptr<T>();
    T* d = out.mutable_data_ptr<T>();
    for (int64_t i = 0; i < norms.numel(); ++i) d[i] = std::min(std::max(n[i], T(lo)), T(hi)) / radius;
  }
  void step_accepted(double quality) {
    const T c = T(2) * T(quality) - T(1);
    radius = std::min(radius / std::max(T(1) - c * c * c, T(1.0 / 3.0)), max_radius);
    decrease_factor = T(2);
  }
  void step_rejected() {
    radius = radius / decrease_factor;
    decrease_factor = T(2) * decrease_factor;
  }
};

template <typename T>
struct Minimizer {
  const Evaluator<T>& e;
  const Options& o;
  bool dense;  // dense_schur, else iterative_schur
  std::chrono::steady_clock::time_point start = std::chrono::steady_clock::now();
  Tensor cameras, points, camera_scale, point_scale;  // the scales (Cf, nc), (Nf, 3)
  Linearization here;  // its Jacobian scaled by (camera_scale, point_scale)
  Scaling scaling;
  // A step's tensors, reused from step to step (reuse): the damping, the elimination (kept only
  // for a small problem: Evaluator::kept_buffers), the camera and point steps, the candidate point, and
  // conjugate gradients' vectors.
  Tensor camera_damping, point_damping, y, y_points, delta_cameras, delta_points, candidate_cameras, candidate_points;
  Elimination elimination;
  Tensor cg_block_inverse, cg_r, cg_z, cg_p, cg_q, cg_residual;
  Strategy<T> strategy;
  double cost = 0, total_cost = 0, initial_cost = 0, x_norm = 0, gradient_max_norm = 0;
  bool candidate_finite = true;
  int64_t invalid_in_a_row = 0, status = RUNNING, reason = 0;
  double reason_value = 0;
  std::vector<std::array<double, kHistoryColumns>> history;

  Minimizer(const Evaluator<T>& e_, const Options& o_, bool dense_, const Tensor& c, const Tensor& p)
      : e(e_), o(o_), dense(dense_) {
    cameras = c.clone();
    points = p.clone();
    strategy.radius = T(o.initial_radius);
    strategy.max_radius = T(o.max_radius);
  }

  bool stop(int64_t s, int64_t why, double value = 0) {
    status = s;
    reason = why;
    reason_value = value;
    return true;
  }

  void record(int64_t iteration, double cost_change, double step_norm, double relative_decrease, int64_t linear,
              bool successful, double row_cost, double row_gradient) {
    const double t = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    history.push_back({double(iteration), row_cost, cost_change, row_gradient, step_norm, relative_decrease,
                       double(strategy.radius), double(linear), successful ? 1.0 : 0.0, t});
  }

  void run() {
    if (iteration_zero()) return;
    initial_cost = total_cost;
    while (!iterate()) {
    }
  }

  // 1 / (1 + sqrt(norm)) of each squared column norm, in T (the Python loop's torch ops)
  static Tensor jacobi_scale(const Tensor& norms) {
    Tensor out = at::empty_like(norms);
    const T* n = norms.const_data_ptr<T>();
    T* d = out.mutable_data_ptr<T>();
    for (int64_t i = 0; i < norms.numel(); ++i) d[i] = T(1) / (T(1) + std::sqrt(n[i]));
    return out;
  }

  // true when the solve stops
  bool iteration_zero() {
    e.linearize(cameras, points, here);
    std::tie(cost, total_cost) = e.cost(cameras, points);
    initial_cost = total_cost;
    const auto opts = cameras.options();
    Tensor ones_c = at::ones({e.Cf, e.nc}, opts), ones_p = at::ones({e.Nf, 3}, opts);
    // Scaling by ones leaves the Jacobian's values as they are (x * 1 is x) and measures its columns.
    Scaling unscaled;
    e.scale(here, ones_c, ones_p, unscaled);
    if (!unscaled.finite) return stop(NUMERICAL_FAILURE, START_NOT_FINITE);
    if (o.jacobi_scaling) {  // once, at the start: 1 / (1 + |column|), as Ceres
      camera_scale = jacobi_scale(unscaled.sums.camera_norms);
      point_scale = jacobi_scale(unscaled.sums.point_norms);
      e.scale(here, camera_scale, point_scale, scaling);
    } else {
      camera_scale = ones_c;
      point_scale = ones_p;
      scaling = unscaled;
    }
    x_norm = e.norm(cameras, points);
    gradient_max_norm = scaling.gradient_max_norm;
    record(0, 0, 0, 0, 0, true, total_cost, gradient_max_norm);
    return finalize_iteration(true);
  }

  static double dot(const T* a, const T* b, int64_t n) {
    double s = 0;
    for (int64_t i = 0; i < n; ++i) s += double(a[i]) * double(b[i]);
    return double(T(s));
  }

  // Ceres's ITERATIVE_SCHUR (linear.py's IterativeSchur.solve): conjugate gradients on the
  // implicit S, the Schur-Jacobi preconditioner, the quadratic-model stopping rule (eta), the
  // residual from scratch every residual_reset_period iterations. False on a breakdown.
  bool conjugate_gradients(const Tensor& b, const Tensor& blocks, const Tensor& ftf, const Tensor& inv, Tensor& x,
                           int64_t& iterations) {
    const int64_t n = b.numel(), nc = e.nc;
    reuse(x, b.sizes(), b.options(), false, true);
    iterations = 0;
    const T* bp = b.const_data_ptr<T>();
    if (std::all_of(bp, bp + n, [](T v) { return v == T(0); })) return true;
    // The Schur-Jacobi preconditioner: each camera's block inverted here (linalg_cholesky_ex and
    // cholesky_inverse were about ten tensor ops per step, most of a small solve's step).
    TORCH_INTERNAL_ASSERT(blocks.is_contiguous() && blocks.numel() == n * nc);
    reuse(cg_block_inverse, blocks.sizes(), blocks.options());
    std::vector<T> work(nc * nc + 2 * nc);
    const T* A = blocks.const_data_ptr<T>();
    T* B = cg_block_inverse.mutable_data_ptr<T>();
    for (int64_t k = 0; k < n / nc; ++k)
      if (!::imgeom::cholesky_inverse(A + k * nc * nc, nc, B + k * nc * nc, work.data())) return false;
    auto matvec = [&](const Tensor& v, Tensor& out) -> const Tensor& {
      schur_matvec(here.Jc, here.Jp, e.obs_camera, e.point_order, e.point_offsets, inv, ftf, v, out);
      return out;
    };
    reuse(cg_r, b.sizes(), b.options());
    reuse(cg_z, b.sizes(), b.options());
    reuse(cg_p, b.sizes(), b.options(), false, true);
    std::copy_n(bp, n, cg_r.mutable_data_ptr<T>());
    T *rp = cg_r.mutable_data_ptr<T>(), *zp = cg_z.mutable_data_ptr<T>(), *pp = cg_p.mutable_data_ptr<T>(),
      *xp = x.mutable_data_ptr<T>();
    double rho = 1.0, Q0 = 0.0;
    for (int64_t it = 1; it <= o.max_linear_solver_iterations; ++it) {
      iterations = it;
      for (int64_t k = 0; k < n / nc; ++k)  // z = M^-1 r, block by block
        for (int64_t a = 0; a < nc; ++a) {
          T acc = 0;
          for (int64_t q = 0; q < nc; ++q) acc += B[(k * nc + a) * nc + q] * rp[k * nc + q];
          zp[k * nc + a] = acc;
        }
      const double last_rho = rho;
      rho = dot(rp, zp, n);
      if (rho == 0.0 || std::isinf(rho)) return false;
      if (it == 1) {
        std::copy(zp, zp + n, pp);
      } else {
        const double beta = rho / last_rho;
        if (beta == 0.0 || std::isinf(beta)) return false;
        for (int64_t i = 0; i < n; ++i) pp[i] = zp[i] + T(beta) * pp[i];
      }
      const T* qp = matvec(cg_p, cg_q).template const_data_ptr<T>();
      const double pq = dot(pp, qp, n);
      if (pq <= 0 || std::isinf(pq)) break;  // indefinite: no more progress (the step is used)
      const double alpha = rho / pq;
      if (std::isinf(alpha)) return false;
      for (int64_t i = 0; i < n; ++i) xp[i] = xp[i] + T(alpha) * pp[i];
      if (it % o.residual_reset_period == 0) {  // from scratch: the recurrence drifts
        const T* ap = matvec(x, cg_residual).template const_data_ptr<T>();
        for (int64_t i = 0; i < n; ++i) rp[i] = bp[i] - ap[i];
      } else {
        for (int64_t i = 0; i < n; ++i) rp[i] = rp[i] - T(alpha) * qp[i];
      }
      double q1 = 0;  // -x'(b + r)
      for (int64_t i = 0; i < n; ++i) q1 += double(xp[i]) * double(T(bp[i] + rp[i]));
      const double Q1 = -double(T(q1));
      const double zeta = double(it) * (Q1 - Q0) / Q1;
      if (zeta < o.eta) break;
      Q0 = Q1;
    }
    return true;
  }

  // The LM step on the scaled Jacobian, unscaled, into (delta_cameras, delta_points): false where
  // it is invalid.
  bool compute_trust_region_step(double& model_cost_change, int64_t& linear_iterations) {
    const bool valid = trust_region_step(model_cost_change, linear_iterations);
    if (!e.kept_buffers()) {  // S and the point blocks: not alive beside the next Jacobian
      elimination = Elimination();
      y_points.reset();
    }
    return valid;
  }

  bool trust_region_step(double& model_cost_change, int64_t& linear_iterations) {
    strategy.damping(scaling.sums.camera_norms, o.min_diagonal, o.max_diagonal, camera_damping);
    strategy.damping(scaling.sums.point_norms, o.min_diagonal, o.max_diagonal, point_damping);
    eliminate(here.Jc, here.Jp, here.r, e.obs_camera, e.point_order, e.point_offsets, camera_damping, point_damping,
              e.Cf, dense, elimination);
    const Tensor &S = elimination.S, &rhs = elimination.rhs;
    linear_iterations = 1;
    if (!dense) {
      if (!conjugate_gradients(rhs, elimination.blocks, elimination.ftf, elimination.inv, y, linear_iterations))
        return false;
    } else {
      reuse(y, rhs.sizes(), rhs.options());
      T* yp = y.mutable_data_ptr<T>();
      if (S.numel() == 0) {
        std::copy_n(rhs.const_data_ptr<T>(), rhs.numel(), yp);
      } else if (S.size(0) <= kSmallSystem) {
        if (!::imgeom::cholesky_solve<0>(S.template const_data_ptr<T>(), rhs.template const_data_ptr<T>(), S.size(0),
                                         yp))
          return false;
      } else {
        // LAPACK's potrf on S in place (S is this step's own): S's row-major lower triangle is, read
        // column-major, the upper triangle of the same symmetric matrix (uplo 'U', no copy), then
        // U^T z = rhs and U y = z. Why not linalg_cholesky_ex: it zeroes the factor's other triangle
        // row by row across a column-major layout (apply_triu_tril, about 2 ms of a 60 ms Ladybug
        // iteration, serial), and each triangular solve was a dispatch with its own checks.
        TORCH_CHECK(S.is_contiguous() && S.size(0) <= std::numeric_limits<int>::max(), "ba_minimize: S layout");
        const int n = static_cast<int>(S.size(0));
        T* U = elimination.S.template mutable_data_ptr<T>();
        int status = 0;
        at::native::lapackCholesky<T>('U', n, U, n, &status);
        if (status != 0) return false;
        std::copy_n(rhs.const_data_ptr<T>(), rhs.numel(), yp);
        at::native::blasTriangularSolve<T>('L', 'U', 'T', 'N', n, 1, U, n, yp, n);
        at::native::blasTriangularSolve<T>('L', 'U', 'N', 'N', n, 1, U, n, yp, n);
      }
    }
    const T* yp = y.const_data_ptr<T>();
    for (int64_t i = 0; i < y.numel(); ++i)
      if (!std::isfinite(yp[i])) return false;
    model_cost_change = back_substitute(here.Jc, here.Jp, here.r, e.obs_camera, e.point_order, e.point_offsets,
                                        elimination.inv, elimination.etr, y, y_points);
    if (!(model_cost_change > 0.0)) return false;  // also false for nan
    unscaled_step(y, camera_scale, delta_cameras);
    unscaled_step(y_points, point_scale, delta_points);
    return true;
  }

  // -y * scale, element by element, into out (two tensor ops per call were a tenth of a small
  // solve's steps)
  static void unscaled_step(const Tensor& y, const Tensor& scale, Tensor& out) {
    TORCH_INTERNAL_ASSERT(y.is_contiguous() && scale.is_contiguous() && y.numel() == scale.numel());
    reuse(out, {y.numel()}, y.options());
    const T *yp = y.const_data_ptr<T>(), *sp = scale.const_data_ptr<T>();
    T* op = out.mutable_data_ptr<T>();
    for (int64_t i = 0; i < y.numel(); ++i) op[i] = -yp[i] * sp[i];
  }

  bool handle_invalid_step(int64_t iteration) {
    invalid_in_a_row += 1;
    if (invalid_in_a_row >= o.max_consecutive_invalid_steps)
      return stop(NUMERICAL_FAILURE, INVALID_STEPS, double(invalid_in_a_row));
    strategy.step_rejected();
    candidate_finite = true;
    record(iteration, 0, 0, 0, 0, false, total_cost, history.back()[3]);
    return finalize_iteration(false);
  }

  // The candidate becomes the point; false: the Jacobian there is not finite.
  bool handle_successful_step(double candidate_cost, double candidate_total) {
    // The new Jacobians overwrite the old ones (peak memory): the solve stops on a non-finite
    // one, and nothing reads the old ones after an accepted step either way.
    e.linearize(candidate_cameras, candidate_points, here);
    e.scale(here, camera_scale, point_scale, scaling);
    if (!scaling.finite) return false;
    invalid_in_a_row = 0;
    std::swap(cameras, candidate_cameras);  // the old point's tensors: the next candidate's
    std::swap(points, candidate_points);
    cost = candidate_cost;
    total_cost = candidate_total;
    x_norm = e.norm(cameras, points);
    gradient_max_norm = scaling.gradient_max_norm;
    return true;
  }

  bool iterate() {
    const int64_t iteration = int64_t(history.back()[0]) + 1;
    double model_cost_change = 0;
    int64_t linear_iterations = 0;
    if (!compute_trust_region_step(model_cost_change, linear_iterations)) return handle_invalid_step(iteration);
    const T *dcp = delta_cameras.const_data_ptr<T>(), *dpp = delta_points.const_data_ptr<T>();
    e.plus(cameras, points, dcp, dpp, candidate_cameras, candidate_points);
    const auto [candidate_cost, candidate_total] = e.cost(candidate_cameras, candidate_points);
    double dc2 = 0, dp2 = 0;
    for (int64_t i = 0; i < delta_cameras.numel(); ++i) dc2 += double(dcp[i]) * double(dcp[i]);
    for (int64_t i = 0; i < delta_points.numel(); ++i) dp2 += double(dpp[i]) * double(dpp[i]);
    const double step_norm = std::sqrt(double(T(dc2)) + double(T(dp2)));
    // A tiny step onto a non-finite cost is no convergence: the radius shrinks on.
    if (std::isfinite(candidate_cost) && step_norm <= o.parameter_tolerance * (x_norm + o.parameter_tolerance))
      return stop(PARAMETER_TOLERANCE, PARAMETER_STEP, step_norm);
    const double cost_change = cost - candidate_cost;
    if (std::abs(cost_change) <= o.function_tolerance * cost)
      return stop(FUNCTION_TOLERANCE, FUNCTION_CHANGE, std::abs(cost_change) / cost);
    const double relative_decrease = cost_change / model_cost_change;
    bool successful;
    if (relative_decrease > o.min_relative_decrease) {
      if (!handle_successful_step(candidate_cost, candidate_total))
        return stop(NUMERICAL_FAILURE, ACCEPTED_NOT_FINITE);
      strategy.step_accepted(relative_decrease);
      successful = true;
    } else {
      strategy.step_rejected();
      successful = false;
      candidate_finite = std::isfinite(candidate_cost);
    }
    record(iteration, cost_change, step_norm, relative_decrease, linear_iterations, successful,
           successful ? total_cost : candidate_total, gradient_max_norm);
    return finalize_iteration(successful);
  }

  bool finalize_iteration(bool step_is_successful) {
    const auto& last = history.back();
    if (last[0] >= double(o.max_iterations)) return stop(MAX_ITERATIONS, ITERATIONS, last[0]);
    if (step_is_successful && last[3] <= o.gradient_tolerance) return stop(GRADIENT_TOLERANCE, GRADIENT, last[3]);
    if (last[6] <= o.min_radius) {
      if (!step_is_successful && !candidate_finite) return stop(NUMERICAL_FAILURE, SHRANK_ON_NON_FINITE);
      return stop(MIN_TRUST_REGION_RADIUS, RADIUS, last[6]);
    }
    return false;
  }
};

void check_shape(bool ok, const char* name, const Tensor& t, const std::string& expected,
                 const char* fn = "ba_minimize") {
  TORCH_CHECK_VALUE(ok, fn, ": argument '", name, "' must have shape ", expected, ", got ", ::imgeom::fmt_shape(t.sizes()));
}

// fn's tensors are all on the CPU: its kernels read them as host arrays.
void check_on_cpu(const char* fn, std::initializer_list<const Tensor*> tensors) {
  for (const Tensor* t : tensors) TORCH_CHECK(t->device().is_cpu(), fn, ": tensors must be on the CPU, got ", t->device());
}

// One index tensor: int64, CPU, (n,) with entries in [lo, hi)
// The first i < n with p[i] outside [lo, hi), or -1.
int64_t first_outside(const int64_t* p, int64_t n, int64_t lo, int64_t hi) {
  for (int64_t i = 0; i < n; ++i)
    if (p[i] < lo || p[i] >= hi) return i;
  return -1;
}

void check_index(const char* name, const Tensor& t, int64_t n, int64_t lo, int64_t hi,
                 const char* fn = "ba_minimize") {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kLong, fn, ": argument '", name, "' must be int64, got ", t.scalar_type());
  check_shape(t.dim() == 1 && (n < 0 || t.size(0) == n), name, t, "(" + (n < 0 ? std::string("n") : std::to_string(n)) + ",)", fn);
  const int64_t* p = t.const_data_ptr<int64_t>();
  const int64_t i = first_outside(p, t.numel(), lo, hi);
  TORCH_CHECK_VALUE(i < 0, fn, ": argument '", name, "'[", i, "] is ", p[i], ", expected ", lo, "..", hi - 1);
}

// The solve from (cameras, points), in the Structure's index arrays (torch_imgeom/ba/problem.py).
// Returns (cameras, points, history (iterations, 10) float64, summary (5,) float64: initial
// cost, final cost, status, reason, the reason's value).
std::tuple<Tensor, Tensor, Tensor, Tensor> ba_minimize(
    const Tensor& cameras_arg, const Tensor& points_arg, const Tensor& camera_index_arg, const Tensor& point_index_arg,
    const Tensor& observations_arg, const Tensor& obs_camera_arg, const Tensor& point_order_arg,
    const Tensor& point_offsets_arg, const Tensor& active_arg, const Tensor& free_cameras_arg,
    const Tensor& free_points_arg, int64_t tangent, c10::string_view projection, c10::string_view solver,
    int64_t loss, double loss_scale, at::ArrayRef<double> options) {
  // The loop's own tensor ops need no autograd (the op has no derivative; its results are plain
  // tensors): dispatched below the autograd and view-tracking kernels, which were a tenth of a small
  // solve (a view's autograd metadata, the autograd kernel's checks, for every op on every iteration).
  at::AutoDispatchBelowADInplaceOrView below_autograd;
  check_on_cpu("ba_minimize", {&cameras_arg, &points_arg, &camera_index_arg, &point_index_arg, &observations_arg,
                               &obs_camera_arg, &point_order_arg, &point_offsets_arg, &active_arg, &free_cameras_arg,
                               &free_points_arg});
  // contiguous first: the checks and the loop read them as flat arrays
  const Tensor cameras_in = cameras_arg.contiguous(), points_in = points_arg.contiguous(),
               camera_index_in = camera_index_arg.contiguous(), point_index_in = point_index_arg.contiguous(),
               observations_in = observations_arg.contiguous(), obs_camera_in = obs_camera_arg.contiguous(),
               point_order_in = point_order_arg.contiguous(), point_offsets_in = point_offsets_arg.contiguous(),
               active_in = active_arg.contiguous(), free_cameras_in = free_cameras_arg.contiguous(),
               free_points_in = free_points_arg.contiguous();
  TORCH_CHECK_TYPE(cameras_in.scalar_type() == at::kFloat || cameras_in.scalar_type() == at::kDouble,
                   "ba_minimize: argument 'cameras' must be float32 or float64, got ", cameras_in.scalar_type());
  TORCH_CHECK_TYPE(points_in.scalar_type() == cameras_in.scalar_type() &&
                       observations_in.scalar_type() == cameras_in.scalar_type(),
                   "ba_minimize: 'points' and 'observations' must be of the cameras' dtype ",
                   cameras_in.scalar_type(), ", got ", points_in.scalar_type(), " and ", observations_in.scalar_type());
  check_shape(cameras_in.dim() == 2, "cameras", cameras_in, "(C, P)");
  check_shape(points_in.dim() == 2 && points_in.size(1) == 3, "points", points_in, "(N, 3)");
  const int64_t C = cameras_in.size(0), N = points_in.size(0), P = cameras_in.size(1);
  check_shape(observations_in.dim() == 2 && observations_in.size(1) == 2, "observations", observations_in, "(O, 2)");
  const int64_t O = observations_in.size(0);
  TORCH_CHECK_VALUE(tangent >= 1 && tangent <= P, "ba_minimize: 'tangent' must be in 1..", P, ", got ", tangent);
  check_index("camera_index", camera_index_in, O, 0, C);
  check_index("point_index", point_index_in, O, 0, N);
  check_index("free_cameras", free_cameras_in, -1, 0, C);
  check_index("free_points", free_points_in, -1, 0, N);
  const int64_t Cf = free_cameras_in.numel(), Nf = free_points_in.numel();
  check_index("obs_camera", obs_camera_in, O, -1, Cf);
  check_index("point_order", point_order_in, -1, 0, O);
  check_index("point_offsets", point_offsets_in, Nf + 1, 0, point_order_in.numel() + 1);
  TORCH_CHECK_TYPE(active_in.scalar_type() == at::kBool, "ba_minimize: argument 'active' must be bool, got ",
                   active_in.scalar_type());
  check_shape(active_in.dim() == 1 && active_in.size(0) == O, "active", active_in, "(" + std::to_string(O) + ",)");
  TORCH_CHECK_VALUE(loss >= 0 && loss <= 2, "ba_minimize: 'loss' must be 0 (trivial), 1 (huber) or 2 (cauchy), got ",
                    loss);
  TORCH_CHECK_VALUE(loss == 0 || (loss_scale > 0 && std::isfinite(loss_scale)),
                    "ba_minimize: 'loss_scale' must be positive and finite, got ", loss_scale);
  TORCH_CHECK_VALUE(options.size() == 15, "ba_minimize: 'options' must have 15 entries, got ", options.size());
  const Options o{int64_t(options[0]), options[1],  options[2],           options[3],           options[4],
                  options[5],          options[6],  options[7],           options[8],           options[9],
                  options[10] != 0.0,  int64_t(options[11]), int64_t(options[12]), options[13], int64_t(options[14])};
  TORCH_CHECK_VALUE(o.residual_reset_period >= 1, "ba_minimize: 'residual_reset_period' must be positive, got ",
                    o.residual_reset_period);
  const bool dense = solver == "dense_schur";
  TORCH_CHECK_VALUE(dense || solver == "iterative_schur",
                    "ba_minimize: 'solver' must be 'dense_schur' or 'iterative_schur', got '", std::string(solver), "'");
  // the camera model's ops, by qualified name: "torch_imgeom::project_points_bal" and its twin
  // "torch_imgeom::project_points_bal_jacobians" (the schemas are checked by typed() below)
  const std::string name(projection);
  const auto handle = c10::Dispatcher::singleton().findSchema({name, ""});
  const auto jacobians_handle = c10::Dispatcher::singleton().findSchema({name + "_jacobians", ""});
  TORCH_CHECK_VALUE(handle.has_value() && jacobians_handle.has_value(), "ba_minimize: 'projection' must name ",
                    "an op 'namespace::name' with a 'namespace::name_jacobians' twin, got '", name, "'");

  const Tensor &cameras = cameras_in, &points = points_in, &active = active_in, &free_cameras = free_cameras_in,
               &free_points = free_points_in;
  Tensor out_cameras, out_points;
  std::vector<std::array<double, kHistoryColumns>> history;
  std::array<double, 5> summary{};
  AT_DISPATCH_FLOATING_TYPES(cameras.scalar_type(), "ba_minimize", [&] {
    using T = scalar_t;
    Evaluator<T> e{handle->typed<Tensor(const Tensor&, const Tensor&)>(),
                   jacobians_handle->typed<std::tuple<Tensor, Tensor, Tensor>(const Tensor&, const Tensor&)>(),
                   camera_index_in,
                   point_index_in,
                   observations_in,
                   obs_camera_in,
                   point_order_in,
                   point_offsets_in,
                   active.const_data_ptr<bool>(),
                   free_cameras.const_data_ptr<int64_t>(),
                   free_points.const_data_ptr<int64_t>(),
                   O,
                   Cf,
                   Nf,
                   P,
                   tangent,
                   Loss<T>{int(loss), T(loss_scale), T(loss_scale * loss_scale), T(2.0 * loss_scale)},
                   {},
                   {},
                   {},
                   direct_projection<T>(name, O, P)};
    Minimizer<T> m(e, o, dense, cameras, points);
    m.run();
    out_cameras = m.cameras;
    out_points = m.points;
    history = std::move(m.history);
    summary = {m.initial_cost, m.total_cost, double(m.status), double(m.reason), m.reason_value};
  });
  Tensor h = at::empty({int64_t(history.size()), kHistoryColumns}, at::kDouble);
  double* hp = h.mutable_data_ptr<double>();
  for (size_t i = 0; i < history.size(); ++i) std::copy(history[i].begin(), history[i].end(), hp + i * kHistoryColumns);
  Tensor s = at::empty({5}, at::kDouble);
  std::copy(summary.begin(), summary.end(), s.mutable_data_ptr<double>());
  return {out_cameras, out_points, h, s};
}

// torch_imgeom/ba/problem.py's build_structure in one pass over the observations (its torch twin
// is about 25 small tensor ops: a quarter of a small solve's setup). The same arrays, the same
// numbering: slots in camera and point order, each point's observations in observation order.
// Returns (camera_slot, point_slot, obs_camera, obs_point, point_order, point_offsets, active,
// free_cameras, free_points, counts: unobserved cameras, unobserved points, points seen once
// (free, with one observation), active observations).
std::vector<Tensor> ba_structure(const Tensor& camera_index_arg, const Tensor& point_index_arg,
                                 const Tensor& camera_fixed_arg, const Tensor& point_fixed_arg,
                                 const std::optional<Tensor>& seen_cameras_arg) {
  const char* fn = "ba_structure";
  auto check_vector = [&](const char* name, const Tensor& t, at::ScalarType type) {
    TORCH_CHECK(t.device().is_cpu(), fn, ": argument '", name, "' must be on the CPU, got ", t.device());
    TORCH_CHECK_TYPE(t.scalar_type() == type, fn, ": argument '", name, "' must be ",
                     type == at::kLong ? "int64" : "bool", ", got ", t.scalar_type());
    TORCH_CHECK_VALUE(t.dim() == 1, fn, ": argument '", name, "' must have shape (n,), got ",
                      ::imgeom::fmt_shape(t.sizes()));
  };
  check_vector("camera_index", camera_index_arg, at::kLong);
  check_vector("point_index", point_index_arg, at::kLong);
  check_vector("camera_fixed", camera_fixed_arg, at::kBool);
  check_vector("point_fixed", point_fixed_arg, at::kBool);
  const int64_t O = camera_index_arg.numel(), C = camera_fixed_arg.numel(), N = point_fixed_arg.numel();
  TORCH_CHECK_VALUE(point_index_arg.numel() == O, fn, ": argument 'point_index' must have shape (", O,
                    ",) like 'camera_index', got ", ::imgeom::fmt_shape(point_index_arg.sizes()));
  const Tensor camera_index = camera_index_arg.contiguous(), point_index = point_index_arg.contiguous();
  const Tensor camera_fixed = camera_fixed_arg.contiguous(), point_fixed = point_fixed_arg.contiguous();
  check_index("camera_index", camera_index, O, 0, C, fn);
  check_index("point_index", point_index, O, 0, N, fn);
  const int64_t *ci = camera_index.const_data_ptr<int64_t>(), *pi = point_index.const_data_ptr<int64_t>();
  const bool *cfix = camera_fixed.const_data_ptr<bool>(), *pfix = point_fixed.const_data_ptr<bool>();
  const auto longs = at::TensorOptions().dtype(at::kLong);

  std::vector<int64_t> point_count(N, 0);
  std::vector<char> camera_seen(C, 0);
  for (int64_t o = 0; o < O; ++o) {
    camera_seen[ci[o]] = 1;
    point_count[pi[o]] += 1;
  }
  if (seen_cameras_arg.has_value()) {
    const Tensor& seen = *seen_cameras_arg;
    check_vector("seen_cameras", seen, at::kBool);
    TORCH_CHECK_VALUE(seen.numel() == C, fn, ": argument 'seen_cameras' must have shape (", C,
                      ",) like 'camera_fixed', got ", ::imgeom::fmt_shape(seen.sizes()));
    const Tensor s = seen.contiguous();
    std::copy_n(s.const_data_ptr<bool>(), C, camera_seen.begin());
  }
  Tensor camera_slot = at::empty({C}, longs), point_slot = at::empty({N}, longs);
  int64_t *cslot = camera_slot.mutable_data_ptr<int64_t>(), *pslot = point_slot.mutable_data_ptr<int64_t>();
  int64_t Cf = 0, Nf = 0, unobserved_cameras = 0, unobserved_points = 0, seen_once = 0;
  for (int64_t c = 0; c < C; ++c) {
    cslot[c] = !cfix[c] && camera_seen[c] ? Cf++ : -1;
    unobserved_cameras += !cfix[c] && !camera_seen[c];
  }
  for (int64_t p = 0; p < N; ++p) {
    pslot[p] = !pfix[p] && point_count[p] > 0 ? Nf++ : -1;
    unobserved_points += !pfix[p] && point_count[p] == 0;
    seen_once += !pfix[p] && point_count[p] == 1;
  }
  Tensor free_cameras = at::empty({Cf}, longs), free_points = at::empty({Nf}, longs);
  int64_t *fc = free_cameras.mutable_data_ptr<int64_t>(), *fp = free_points.mutable_data_ptr<int64_t>();
  for (int64_t c = 0; c < C; ++c)
    if (cslot[c] >= 0) fc[cslot[c]] = c;
  for (int64_t p = 0; p < N; ++p)
    if (pslot[p] >= 0) fp[pslot[p]] = p;

  // the observations of free points grouped by point slot, in observation order (a counting sort:
  // argsort(stable=True) of the torch twin)
  Tensor obs_camera = at::empty({O}, longs), obs_point = at::empty({O}, longs), active = at::empty({O}, at::kBool);
  Tensor point_offsets = at::empty({Nf + 1}, longs);
  int64_t *oc = obs_camera.mutable_data_ptr<int64_t>(), *op = obs_point.mutable_data_ptr<int64_t>(),
          *offsets = point_offsets.mutable_data_ptr<int64_t>();
  bool* act = active.mutable_data_ptr<bool>();
  offsets[0] = 0;
  for (int64_t k = 0; k < Nf; ++k) offsets[k + 1] = offsets[k] + point_count[fp[k]];
  int64_t num_active = 0;
  for (int64_t o = 0; o < O; ++o) {
    oc[o] = cslot[ci[o]];
    op[o] = pslot[pi[o]];
    act[o] = oc[o] >= 0 || op[o] >= 0;
    num_active += act[o];
  }
  Tensor point_order = at::empty({offsets[Nf]}, longs);
  int64_t* order = point_order.mutable_data_ptr<int64_t>();
  std::vector<int64_t> next(offsets, offsets + Nf);
  for (int64_t o = 0; o < O; ++o)
    if (op[o] >= 0) order[next[op[o]]++] = o;
  Tensor counts = at::empty({4}, longs);
  int64_t* cp = counts.mutable_data_ptr<int64_t>();
  cp[0] = unobserved_cameras;
  cp[1] = unobserved_points;
  cp[2] = seen_once;
  cp[3] = num_active;
  return {camera_slot, point_slot, obs_camera, obs_point, point_order, point_offsets, active, free_cameras, free_points, counts};
}

// Observations whose point is behind its camera: sign * (R(w) X + t)_z <= 0 for cameras whose
// first 6 parameters are w, t (the models' depth, torch_imgeom/ba/cameras.py: sign -1 for BAL's
// camera, which looks down -z). One pass, no gathered copies; the Rodrigues rotation of
// imgeom_math.h, as the rotate_angle_axis op's, its coefficients once per camera. The count as a
// 0-dim int64 tensor.
Tensor ba_count_behind(const Tensor& cameras_arg, const Tensor& points_arg, const Tensor& camera_index_arg,
                        const Tensor& point_index_arg, double sign) {
  const char* fn = "ba_count_behind";
  check_on_cpu(fn, {&cameras_arg, &points_arg, &camera_index_arg, &point_index_arg});
  TORCH_CHECK_TYPE(cameras_arg.scalar_type() == at::kFloat || cameras_arg.scalar_type() == at::kDouble, fn,
                   ": argument 'cameras' must be float32 or float64, got ", cameras_arg.scalar_type());
  TORCH_CHECK_TYPE(points_arg.scalar_type() == cameras_arg.scalar_type(), fn,
                   ": argument 'points' must be of the cameras' dtype ", cameras_arg.scalar_type(), ", got ",
                   points_arg.scalar_type());
  check_shape(cameras_arg.dim() == 2 && cameras_arg.size(1) >= 6, "cameras", cameras_arg, "(C, P) with P >= 6", fn);
  check_shape(points_arg.dim() == 2 && points_arg.size(1) == 3, "points", points_arg, "(N, 3)", fn);
  TORCH_CHECK_VALUE(sign == 1.0 || sign == -1.0, fn, ": 'sign' must be 1 or -1, got ", sign);
  const Tensor cameras = cameras_arg.contiguous(), points = points_arg.contiguous();
  const Tensor camera_index = camera_index_arg.contiguous(), point_index = point_index_arg.contiguous();
  const int64_t O = camera_index.numel(), P = cameras.size(1);
  check_index("camera_index", camera_index, O, 0, cameras.size(0), fn);
  check_index("point_index", point_index, O, 0, points.size(0), fn);
  const int64_t *ci = camera_index.const_data_ptr<int64_t>(), *pi = point_index.const_data_ptr<int64_t>();
  int64_t behind = 0;
  AT_DISPATCH_FLOATING_TYPES(cameras.scalar_type(), "ba_count_behind", [&] {
    using T = scalar_t;
    const T *cs = cameras.const_data_ptr<T>(), *ps = points.const_data_ptr<T>();
    std::vector<::imgeom::Rodrigues<T>> k(cameras.size(0));  // per camera, not per observation
    for (int64_t c = 0; c < cameras.size(0); ++c) k[c] = ::imgeom::rodrigues(cs + c * P, false);
    for (int64_t o = 0; o < O; ++o) {
      const T* camera = cs + ci[o] * P;
      T X[3];
      ::imgeom::rotate_with(k[ci[o]], camera, ps + pi[o] * 3, X);
      behind += T(sign) * (X[2] + camera[5]) <= T(0);
    }
  });
  return at::scalar_tensor(behind, at::TensorOptions().dtype(at::kLong));
}

// What bundle_adjust's input checks look for (torch_imgeom/ba/adjust.py's _check_problem, whose
// torch twin is about fourteen small tensor ops: a fifth of a small solve's call), in one pass over
// each tensor. Returns int64 (8,): the first observation whose camera_index, then point_index, is
// outside 0..C-1 (0..N-1), or -1; then, for observations, cameras and points in that order, the
// first row with a non-finite entry (or -1) and how many rows have one.
Tensor ba_find_bad_inputs(const Tensor& cameras_arg, const Tensor& points_arg, const Tensor& observations_arg,
                          const Tensor& camera_index_arg, const Tensor& point_index_arg) {
  const char* fn = "ba_find_bad_inputs";
  check_on_cpu(fn, {&cameras_arg, &points_arg, &observations_arg, &camera_index_arg, &point_index_arg});
  for (const auto& [name, t] : {std::pair<const char*, const Tensor*>{"cameras", &cameras_arg},
                                {"points", &points_arg},
                                {"observations", &observations_arg}}) {
    TORCH_CHECK_TYPE(t->scalar_type() == at::kFloat || t->scalar_type() == at::kDouble, fn, ": argument '", name,
                     "' must be float32 or float64, got ", t->scalar_type());
    check_shape(t->dim() == 2, name, *t, "(n, k)", fn);
  }
  const int64_t O = observations_arg.size(0);
  std::array<int64_t, 8> found;
  found.fill(-1);
  int k = 0;
  for (const auto& [name, t, count] : {std::tuple<const char*, const Tensor*, int64_t>{"camera_index", &camera_index_arg,
                                                                                        cameras_arg.size(0)},
                                       {"point_index", &point_index_arg, points_arg.size(0)}}) {
    TORCH_CHECK_TYPE(t->scalar_type() == at::kLong, fn, ": argument '", name, "' must be int64, got ", t->scalar_type());
    check_shape(t->dim() == 1 && t->size(0) == O, name, *t, "(" + std::to_string(O) + ",) like 'observations'", fn);
    const Tensor index = t->contiguous();
    found[k++] = first_outside(index.const_data_ptr<int64_t>(), O, 0, count);
  }
  for (const Tensor* arg : {&observations_arg, &cameras_arg, &points_arg}) {
    const Tensor t = arg->contiguous();
    const int64_t rows = t.size(0), cols = t.size(1);
    int64_t first = -1, bad = 0;
    AT_DISPATCH_FLOATING_TYPES(t.scalar_type(), "ba_find_bad_inputs", [&] {
      const scalar_t* v = t.const_data_ptr<scalar_t>();
      for (int64_t i = 0; i < rows; ++i) {
        bool finite = true;
        for (int64_t j = 0; j < cols; ++j) finite = finite && std::isfinite(v[i * cols + j]);
        if (!finite && first < 0) first = i;
        bad += !finite;
      }
    });
    found[k++] = first;
    found[k++] = bad;
  }
  Tensor out = at::empty({8}, at::TensorOptions().dtype(at::kLong));
  std::copy(found.begin(), found.end(), out.mutable_data_ptr<int64_t>());
  return out;
}

// MKL's per-thread count, where torch was built with MKL (a weak reference: null without it).
// The C entry point: mkl_set_num_threads_local is the Fortran one, which takes a pointer.
extern "C" int MKL_Set_Num_Threads_Local(int) __attribute__((weak));

// The calling thread's count for torch's own ops: OpenMP's (omp_set_num_threads is per thread) and
// MKL's local one (0: MKL's global), set to (omp, mkl); returns the previous (omp, mkl). Unlike
// torch.set_num_threads it leaves the process's setting alone, which threads whose first torch op
// runs later start from (torch_imgeom._backend.threads_for_kernels).
std::vector<int64_t> set_torch_threads_here(int64_t omp, int64_t mkl) {
  TORCH_CHECK_VALUE(omp >= 1 && mkl >= 0, "_set_torch_threads_here: counts must be omp >= 1 and mkl >= 0, got ", omp,
                    " and ", mkl);
  int64_t previous_omp = 1, previous_mkl = 0;
#if defined(_OPENMP)
  previous_omp = omp_get_max_threads();
  omp_set_num_threads(static_cast<int>(omp));
#endif
  if (MKL_Set_Num_Threads_Local) previous_mkl = MKL_Set_Num_Threads_Local(static_cast<int>(mkl));
  return {previous_omp, previous_mkl};
}

}  // namespace
}  // namespace ba
}  // namespace imgeom

TORCH_LIBRARY_FRAGMENT(torch_imgeom, m) {
  m.def(
      "ba_minimize(Tensor cameras, Tensor points, Tensor camera_index, Tensor point_index, Tensor observations, "
      "Tensor obs_camera, Tensor point_order, Tensor point_offsets, Tensor active, Tensor free_cameras, "
      "Tensor free_points, int tangent, str projection, str solver, int loss, float loss_scale, float[] options) -> "
      "(Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "ba_structure(Tensor camera_index, Tensor point_index, Tensor camera_fixed, Tensor point_fixed, "
      "Tensor? seen_cameras=None) -> Tensor[]");
  m.def("ba_count_behind(Tensor cameras, Tensor points, Tensor camera_index, Tensor point_index, float sign) -> Tensor");
  m.def(
      "ba_find_bad_inputs(Tensor cameras, Tensor points, Tensor observations, Tensor camera_index, "
      "Tensor point_index) -> Tensor");
  m.def("_set_torch_threads_here(int omp, int mkl) -> int[]");
}

TORCH_LIBRARY_IMPL(torch_imgeom, CompositeExplicitAutograd, m) {
  m.impl("_set_torch_threads_here", &imgeom::ba::set_torch_threads_here);
}

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) {
  m.impl("ba_minimize", &imgeom::ba::ba_minimize);
  m.impl("ba_structure", &imgeom::ba::ba_structure);
  m.impl("ba_count_behind", &imgeom::ba::ba_count_behind);
  m.impl("ba_find_bad_inputs", &imgeom::ba::ba_find_bad_inputs);
}
