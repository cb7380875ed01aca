// CPU kernels of every torch_imgeom op: forward, backward (vector-Jacobian product) and
// explicit Jacobians, float32 and float64, over the flattened broadcast batch.
//
// The per-element math is in imgeom_math.h; this file only loops. Shapes were validated
// by torch_imgeom/_dispatch.py; the kernels recheck device and dtype only, since they are
// also reachable directly as torch.ops.torch_imgeom.*.
#include <Python.h>

#include "imgeom_loops.h"
#include "imgeom_math.h"

using at::Tensor;

namespace imgeom {
namespace {

// Pointer to element i of input j.
#define IMGEOM_IN(j) (p##j + i * s##j)
#define IMGEOM_BIND(b, j)                                     \
  const scalar_t* p##j = (b).template ptr<scalar_t>(j);      \
  const int64_t s##j = (b).inputs[j].stride;

// The dispatch name must be a literal; errors name the op through check_inputs first.
#define IMGEOM_DISPATCH(x, name, ...) AT_DISPATCH_FLOATING_TYPES((x).scalar_type(), "torch_imgeom", __VA_ARGS__)

// --- sinc ---------------------------------------------------------------------------------

Tensor sinc(const Tensor& x) {
  check_inputs("sinc", {x});
  Batch b = flatten_batch({x}, {0});
  Tensor out = empty_rows(b, {}, x);
  IMGEOM_DISPATCH(x, "sinc", [&] {
    IMGEOM_BIND(b, 0);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) { o[i] = sinc_value(*IMGEOM_IN(0)); });
  });
  return out;
}

Tensor sinc_backward(const Tensor& grad, const Tensor& x) {
  check_inputs("sinc_backward", {grad, x});
  Batch b = flatten_batch({grad, x}, {0, 0});
  Tensor out = empty_rows(b, {}, x);
  IMGEOM_DISPATCH(x, "sinc_backward", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) { o[i] = *IMGEOM_IN(0) * sinc_derivative(*IMGEOM_IN(1)); });
  });
  return out.sum_to_size(x.sizes());
}

std::tuple<Tensor, Tensor> sinc_jacobians(const Tensor& x) {
  check_inputs("sinc_jacobians", {x});
  Batch b = flatten_batch({x}, {0});
  Tensor value = empty_rows(b, {}, x), deriv = empty_rows(b, {}, x);
  IMGEOM_DISPATCH(x, "sinc_jacobians", [&] {
    IMGEOM_BIND(b, 0);
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* d = deriv.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) {
      const scalar_t xi = *IMGEOM_IN(0);
      o[i] = sinc_value(xi);
      d[i] = sinc_derivative(xi);
    });
  });
  return {value, deriv};
}

// --- ops of one vector input of any size: (*, n) -> (*, m) ----------------------------------

// Shared plumbing for parameterize / deparameterize / normalize / vector_norm: value
// (*, out), backward (*, n), Jacobian (*, out, n).
template <typename F>
Tensor vector_forward(const char* name, const Tensor& v, std::vector<int64_t> out_tail, int64_t out_row, const F& f) {
  check_inputs(name, {v});
  Batch b = flatten_batch({v}, {1});
  const int64_t n = v.size(-1);
  Tensor out = empty_rows(b, out_tail, v);
  IMGEOM_DISPATCH(v, name, [&] {
    IMGEOM_BIND(b, 0);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) { f(IMGEOM_IN(0), o + i * out_row, n); });
  });
  return out;
}

template <typename F>
Tensor vector_backward(const char* name, const Tensor& grad, const Tensor& v, int64_t grad_tail_dims, const F& f) {
  check_inputs(name, {grad, v});
  Batch b = flatten_batch({v, grad}, {1, grad_tail_dims});
  const int64_t n = v.size(-1);
  std::vector<Tensor> result;
  IMGEOM_DISPATCH(v, name, [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    // Only v's gradient is asked for: sink over v alone.
    Batch only_v = b;
    only_v.inputs.resize(1);
    GradientSink<scalar_t, 1> sink(only_v, v);
    sink.run([&](int64_t i, const std::array<scalar_t*, 1>& g) { f(IMGEOM_IN(0), IMGEOM_IN(1), g[0], n); });
    result = sink.finish();
  });
  return result[0];
}

template <typename F>
std::tuple<Tensor, Tensor> vector_jacobians(const char* name, const Tensor& v, std::vector<int64_t> out_tail,
                                            int64_t out_row, const F& f) {
  check_inputs(name, {v});
  Batch b = flatten_batch({v}, {1});
  const int64_t n = v.size(-1);
  Tensor value = empty_rows(b, out_tail, v);
  Tensor jac = empty_rows(b, {out_row, n}, v);
  IMGEOM_DISPATCH(v, name, [&] {
    IMGEOM_BIND(b, 0);
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* J = jac.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) { f(IMGEOM_IN(0), o + i * out_row, J + i * out_row * n, n); });
  });
  return {value, jac};
}

Tensor parameterize_homogeneous(const Tensor& v_bar) {
  const int64_t n = v_bar.size(-1);
  return vector_forward("parameterize_homogeneous", v_bar, {n - 1}, n - 1,
                        [](auto* x, auto* o, int64_t n) { parameterize_value(x, o, n); });
}
Tensor parameterize_homogeneous_backward(const Tensor& grad, const Tensor& v_bar) {
  return vector_backward("parameterize_homogeneous_backward", grad, v_bar, 1,
                         [](auto* x, auto* g, auto* o, int64_t n) { parameterize_vjp(x, g, o, n); });
}
std::tuple<Tensor, Tensor> parameterize_homogeneous_jacobians(const Tensor& v_bar) {
  const int64_t n = v_bar.size(-1);
  return vector_jacobians("parameterize_homogeneous_jacobians", v_bar, {n - 1}, n - 1,
                          [](auto* x, auto* o, auto* J, int64_t n) { parameterize_jacobians(x, o, J, n); });
}

Tensor deparameterize_homogeneous(const Tensor& v) {
  const int64_t m = v.size(-1);
  return vector_forward("deparameterize_homogeneous", v, {m + 1}, m + 1,
                        [](auto* x, auto* o, int64_t m) { deparameterize_value(x, o, m); });
}
Tensor deparameterize_homogeneous_backward(const Tensor& grad, const Tensor& v) {
  return vector_backward("deparameterize_homogeneous_backward", grad, v, 1,
                         [](auto* x, auto* g, auto* o, int64_t m) { deparameterize_vjp(x, g, o, m); });
}
std::tuple<Tensor, Tensor> deparameterize_homogeneous_jacobians(const Tensor& v) {
  const int64_t m = v.size(-1);
  return vector_jacobians("deparameterize_homogeneous_jacobians", v, {m + 1}, m + 1,
                          [](auto* x, auto* o, auto* J, int64_t m) { deparameterize_jacobians(x, o, J, m); });
}

Tensor normalize_homogeneous_parameter(const Tensor& v) {
  const int64_t m = v.size(-1);
  return vector_forward("normalize_homogeneous_parameter", v, {m}, m,
                        [](auto* x, auto* o, int64_t m) { normalize_value(x, o, m); });
}
Tensor normalize_homogeneous_parameter_backward(const Tensor& grad, const Tensor& v) {
  return vector_backward("normalize_homogeneous_parameter_backward", grad, v, 1,
                         [](auto* x, auto* g, auto* o, int64_t m) { normalize_vjp(x, g, o, m); });
}
std::tuple<Tensor, Tensor> normalize_homogeneous_parameter_jacobians(const Tensor& v) {
  const int64_t m = v.size(-1);
  return vector_jacobians("normalize_homogeneous_parameter_jacobians", v, {m}, m,
                          [](auto* x, auto* o, auto* J, int64_t m) { normalize_jacobians(x, o, J, m); });
}

Tensor vector_norm(const Tensor& v) {
  return vector_forward("vector_norm", v, {}, 1, [](auto* x, auto* o, int64_t n) { *o = norm_value(x, n); });
}
Tensor vector_norm_backward(const Tensor& grad, const Tensor& v) {
  return vector_backward("vector_norm_backward", grad, v, 0,
                         [](auto* x, auto* g, auto* o, int64_t n) { norm_vjp(x, *g, o, n); });
}
std::tuple<Tensor, Tensor> vector_norm_jacobians(const Tensor& v) {
  return vector_jacobians("vector_norm_jacobians", v, {}, 1, [](auto* x, auto* o, auto* J, int64_t n) {
    using T = std::remove_cv_t<std::remove_pointer_t<decltype(J)>>;
    *o = norm_value(x, n);
    norm_vjp(x, T(1), J, n);
  });
}

// --- projective maps: dehom(M x), M (*, 3, K), x (*, K) ---------------------------------------

template <int K>
Tensor projective(const char* name, const Tensor& M, const Tensor& x) {
  check_inputs(name, {M, x});
  Batch b = flatten_batch({M, x}, {2, 1});
  Tensor out = empty_rows(b, {2}, x);
  IMGEOM_DISPATCH(x, name, [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) { projective_value<scalar_t, K>(IMGEOM_IN(0), IMGEOM_IN(1), o + 2 * i); });
  });
  return out;
}

template <int K>
std::tuple<Tensor, Tensor> projective_backward(const char* name, const Tensor& grad, const Tensor& M, const Tensor& x) {
  check_inputs(name, {grad, M, x});
  Batch b = flatten_batch({M, x, grad}, {2, 1, 1});
  std::vector<Tensor> result;
  IMGEOM_DISPATCH(x, name, [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    IMGEOM_BIND(b, 2);
    GradientSink<scalar_t, 2> sink(b, x);
    sink.run([&](int64_t i, const std::array<scalar_t*, 2>& g) {
      projective_vjp<scalar_t, K>(IMGEOM_IN(0), IMGEOM_IN(1), IMGEOM_IN(2), g[0], g[1]);
    });
    result = sink.finish();
  });
  return {result[0], result[1]};
}

template <int K>
std::tuple<Tensor, Tensor, Tensor> projective_jac(const char* name, const Tensor& M, const Tensor& x) {
  check_inputs(name, {M, x});
  Batch b = flatten_batch({M, x}, {2, 1});
  Tensor value = empty_rows(b, {2}, x), J_M = empty_rows(b, {2, 3 * K}, x), J_x = empty_rows(b, {2, K}, x);
  IMGEOM_DISPATCH(x, name, [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* jm = J_M.mutable_data_ptr<scalar_t>();
    scalar_t* jx = J_x.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) {
      projective_jacobians<scalar_t, K>(IMGEOM_IN(0), IMGEOM_IN(1), o + 2 * i, jm + 6 * K * i, jx + 2 * K * i);
    });
  });
  return {value, J_M, J_x};
}

Tensor project_points(const Tensor& P, const Tensor& X) { return projective<4>("project_points", P, X); }
std::tuple<Tensor, Tensor> project_points_backward(const Tensor& grad, const Tensor& P, const Tensor& X) {
  return projective_backward<4>("project_points_backward", grad, P, X);
}
std::tuple<Tensor, Tensor, Tensor> project_points_jacobians(const Tensor& P, const Tensor& X) {
  return projective_jac<4>("project_points_jacobians", P, X);
}
Tensor apply_homography(const Tensor& H, const Tensor& x) { return projective<3>("apply_homography", H, x); }
std::tuple<Tensor, Tensor> apply_homography_backward(const Tensor& grad, const Tensor& H, const Tensor& x) {
  return projective_backward<3>("apply_homography_backward", grad, H, x);
}
std::tuple<Tensor, Tensor, Tensor> apply_homography_jacobians(const Tensor& H, const Tensor& x) {
  return projective_jac<3>("apply_homography_jacobians", H, x);
}

// --- affine: A (*, m, n), t (*, m), v (*, n) ---------------------------------------------------

Tensor affine_transform(const Tensor& A, const Tensor& t, const Tensor& v) {
  check_inputs("affine_transform", {A, t, v});
  const int64_t m = A.size(-2), n = A.size(-1);
  Batch b = flatten_batch({A, t, v}, {2, 1, 1});
  Tensor out = empty_rows(b, {m}, v);
  IMGEOM_DISPATCH(v, "affine_transform", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    IMGEOM_BIND(b, 2);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel,
                     [&](int64_t i) { affine_value(IMGEOM_IN(0), IMGEOM_IN(1), IMGEOM_IN(2), o + m * i, m, n); });
  });
  return out;
}

std::tuple<Tensor, Tensor, Tensor> affine_transform_backward(const Tensor& grad, const Tensor& A, const Tensor& t,
                                                             const Tensor& v) {
  check_inputs("affine_transform_backward", {grad, A, t, v});
  const int64_t m = A.size(-2), n = A.size(-1);
  Batch b = flatten_batch({A, t, v, grad}, {2, 1, 1, 1});
  std::vector<Tensor> result;
  IMGEOM_DISPATCH(v, "affine_transform_backward", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 2);
    IMGEOM_BIND(b, 3);
    GradientSink<scalar_t, 3> sink(b, v);
    sink.run([&](int64_t i, const std::array<scalar_t*, 3>& g) {
      affine_vjp(IMGEOM_IN(0), IMGEOM_IN(2), IMGEOM_IN(3), g[0], g[1], g[2], m, n);
    });
    result = sink.finish();
  });
  return {result[0], result[1], result[2]};
}

std::tuple<Tensor, Tensor, Tensor, Tensor> affine_transform_jacobians(const Tensor& A, const Tensor& t,
                                                                      const Tensor& v) {
  check_inputs("affine_transform_jacobians", {A, t, v});
  const int64_t m = A.size(-2), n = A.size(-1);
  Batch b = flatten_batch({A, t, v}, {2, 1, 1});
  Tensor value = empty_rows(b, {m}, v), J_A = empty_rows(b, {m, m * n}, v), J_t = empty_rows(b, {m, m}, v),
         J_v = empty_rows(b, {m, n}, v);
  IMGEOM_DISPATCH(v, "affine_transform_jacobians", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    IMGEOM_BIND(b, 2);
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* ja = J_A.mutable_data_ptr<scalar_t>();
    scalar_t* jt = J_t.mutable_data_ptr<scalar_t>();
    scalar_t* jv = J_v.mutable_data_ptr<scalar_t>();
    for_each_element(b.numel, [&](int64_t i) {
      affine_jacobians(IMGEOM_IN(0), IMGEOM_IN(1), IMGEOM_IN(2), o + m * i, ja + m * m * n * i, jt + m * m * i,
                       jv + m * n * i, m, n);
    });
  });
  return {value, J_A, J_t, J_v};
}

// --- rotation: omega (*, 3), v (*, 3) ------------------------------------------------------------

Tensor rotate_angle_axis(const Tensor& omega, const Tensor& v) {
  check_inputs("rotate_angle_axis", {omega, v});
  Batch b = flatten_batch({omega, v}, {1, 1});
  Tensor out = empty_rows(b, {3}, v);
  IMGEOM_DISPATCH(v, "rotate_angle_axis", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    if (s0 == 0) {  // one rotation for the whole batch: its coefficients once
      const Rodrigues<scalar_t> k = rodrigues(p0, false);
      for_each_element(b.numel, [&](int64_t i) { rotate_with(k, p0, IMGEOM_IN(1), o + 3 * i); });
    } else {
      for_each_rodrigues(b.numel, p0, s0, false, [&](int64_t i, const Rodrigues<scalar_t>& k) {
        rotate_with(k, IMGEOM_IN(0), IMGEOM_IN(1), o + 3 * i);
      });
    }
  });
  return out;
}

std::tuple<Tensor, Tensor> rotate_angle_axis_backward(const Tensor& grad, const Tensor& omega, const Tensor& v) {
  check_inputs("rotate_angle_axis_backward", {grad, omega, v});
  Batch b = flatten_batch({omega, v, grad}, {1, 1, 1});
  std::vector<Tensor> result;
  IMGEOM_DISPATCH(v, "rotate_angle_axis_backward", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    IMGEOM_BIND(b, 2);
    GradientSink<scalar_t, 2> sink(b, v);
    sink.run_rodrigues(p0, s0, true, [&](int64_t i, const std::array<scalar_t*, 2>& g, const Rodrigues<scalar_t>& k) {
      rotate_vjp_with(k, IMGEOM_IN(0), IMGEOM_IN(1), IMGEOM_IN(2), g[0], g[1]);
    });
    result = sink.finish();
  });
  return {result[0], result[1]};
}

std::tuple<Tensor, Tensor, Tensor> rotate_angle_axis_jacobians(const Tensor& omega, const Tensor& v) {
  check_inputs("rotate_angle_axis_jacobians", {omega, v});
  Batch b = flatten_batch({omega, v}, {1, 1});
  Tensor value = empty_rows(b, {3}, v), J_omega = empty_rows(b, {3, 3}, v), J_v = empty_rows(b, {3, 3}, v);
  IMGEOM_DISPATCH(v, "rotate_angle_axis_jacobians", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* jw = J_omega.mutable_data_ptr<scalar_t>();
    scalar_t* jv = J_v.mutable_data_ptr<scalar_t>();
    for_each_rodrigues(b.numel, p0, s0, true, [&](int64_t i, const Rodrigues<scalar_t>& k) {
      const scalar_t* w = IMGEOM_IN(0);
      const scalar_t* x = IMGEOM_IN(1);
      rotate_with(k, w, x, o + 3 * i);
      rotate_jacobian_omega_with(k, w, x, jw + 9 * i);
      rotation_matrix_with(k, w, jv + 9 * i);
    });
  });
  return {value, J_omega, J_v};
}

Tensor angle_axis_to_rotation_matrix(const Tensor& omega) {
  check_inputs("angle_axis_to_rotation_matrix", {omega});
  Batch b = flatten_batch({omega}, {1});
  Tensor out = empty_rows(b, {3, 3}, omega);
  IMGEOM_DISPATCH(omega, "angle_axis_to_rotation_matrix", [&] {
    IMGEOM_BIND(b, 0);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for_each_rodrigues(b.numel, p0, s0, false, [&](int64_t i, const Rodrigues<scalar_t>& k) {
      rotation_matrix_with(k, IMGEOM_IN(0), o + 9 * i);
    });
  });
  return out;
}

Tensor angle_axis_to_rotation_matrix_backward(const Tensor& grad, const Tensor& omega) {
  check_inputs("angle_axis_to_rotation_matrix_backward", {grad, omega});
  Batch b = flatten_batch({omega, grad}, {1, 2});
  std::vector<Tensor> result;
  IMGEOM_DISPATCH(omega, "angle_axis_to_rotation_matrix_backward", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    Batch only_omega = b;
    only_omega.inputs.resize(1);
    GradientSink<scalar_t, 1> sink(only_omega, omega);
    sink.run_rodrigues(p0, s0, true, [&](int64_t i, const std::array<scalar_t*, 1>& g, const Rodrigues<scalar_t>& k) {
      rotation_matrix_vjp_with(k, IMGEOM_IN(0), IMGEOM_IN(1), g[0]);
    });
    result = sink.finish();
  });
  return result[0];
}

std::tuple<Tensor, Tensor> angle_axis_to_rotation_matrix_jacobians(const Tensor& omega) {
  check_inputs("angle_axis_to_rotation_matrix_jacobians", {omega});
  Batch b = flatten_batch({omega}, {1});
  Tensor value = empty_rows(b, {3, 3}, omega), jac = empty_rows(b, {9, 3}, omega);
  IMGEOM_DISPATCH(omega, "angle_axis_to_rotation_matrix_jacobians", [&] {
    IMGEOM_BIND(b, 0);
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* J = jac.mutable_data_ptr<scalar_t>();
    for_each_rodrigues(b.numel, p0, s0, true, [&](int64_t i, const Rodrigues<scalar_t>& k) {
      const scalar_t* w = IMGEOM_IN(0);
      rotation_matrix_with(k, w, o + 9 * i);
      rotation_matrix_jacobian_with(k, w, J + 27 * i);
    });
  });
  return {value, jac};
}

// --- normalized projection: omega, t, X (*, 3) ------------------------------------------------------

Tensor project_points_normalized(const Tensor& omega, const Tensor& t, const Tensor& X) {
  check_inputs("project_points_normalized", {omega, t, X});
  Batch b = flatten_batch({omega, t, X}, {1, 1, 1});
  Tensor out = empty_rows(b, {2}, X);
  IMGEOM_DISPATCH(X, "project_points_normalized", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    IMGEOM_BIND(b, 2);
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    for_each_rodrigues(b.numel, p0, s0, false, [&](int64_t i, const Rodrigues<scalar_t>& k) {
      normalized_value_with(k, IMGEOM_IN(0), IMGEOM_IN(1), IMGEOM_IN(2), o + 2 * i);
    });
  });
  return out;
}

std::tuple<Tensor, Tensor, Tensor> project_points_normalized_backward(const Tensor& grad, const Tensor& omega,
                                                                      const Tensor& t, const Tensor& X) {
  check_inputs("project_points_normalized_backward", {grad, omega, t, X});
  Batch b = flatten_batch({omega, t, X, grad}, {1, 1, 1, 1});
  std::vector<Tensor> result;
  IMGEOM_DISPATCH(X, "project_points_normalized_backward", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    IMGEOM_BIND(b, 2);
    IMGEOM_BIND(b, 3);
    GradientSink<scalar_t, 3> sink(b, X);
    sink.run_rodrigues(p0, s0, true, [&](int64_t i, const std::array<scalar_t*, 3>& g, const Rodrigues<scalar_t>& k) {
      normalized_vjp_with(k, IMGEOM_IN(0), IMGEOM_IN(1), IMGEOM_IN(2), IMGEOM_IN(3), g[0], g[1], g[2]);
    });
    result = sink.finish();
  });
  return {result[0], result[1], result[2]};
}

std::tuple<Tensor, Tensor, Tensor, Tensor> project_points_normalized_jacobians(const Tensor& omega, const Tensor& t,
                                                                               const Tensor& X) {
  check_inputs("project_points_normalized_jacobians", {omega, t, X});
  Batch b = flatten_batch({omega, t, X}, {1, 1, 1}, /*allow_inner=*/true);
  Tensor value = empty_rows(b, {2}, X), J_omega = empty_rows(b, {2, 3}, X), J_t = empty_rows(b, {2, 3}, X),
         J_X = empty_rows(b, {2, 3}, X);
  IMGEOM_DISPATCH(X, "project_points_normalized_jacobians", [&] {
    IMGEOM_BIND(b, 0);
    IMGEOM_BIND(b, 1);
    IMGEOM_BIND(b, 2);
    scalar_t* o = value.mutable_data_ptr<scalar_t>();
    scalar_t* jw = J_omega.mutable_data_ptr<scalar_t>();
    scalar_t* jt = J_t.mutable_data_ptr<scalar_t>();
    scalar_t* jx = J_X.mutable_data_ptr<scalar_t>();
    const int64_t n0 = b.inputs[0].inner, n1 = b.inputs[1].inner, n2 = b.inputs[2].inner;
    auto row = [](const scalar_t* p, int64_t s, int64_t n, int64_t i) { return p + (n == 1 ? i : i / n) * s; };
    if (n0 == 1) {
      for_each_rodrigues(b.numel, p0, s0, true, [&](int64_t i, const Rodrigues<scalar_t>& k) {
        normalized_jacobians_with(k, IMGEOM_IN(0), row(p1, s1, n1, i), row(p2, s2, n2, i), o + 2 * i, jw + 6 * i,
                                  jt + 6 * i, jx + 6 * i);
      });
      return;
    }
    // omega constant over n0 consecutive elements (a camera and its points): its Rodrigues
    // coefficients and R once per camera, a block of cameras at a time.
    const int64_t cameras = b.numel / n0;
    at::parallel_for(0, cameras, std::max<int64_t>(1, kGrain / n0), [&](int64_t begin, int64_t end) {
      RodriguesBlock<scalar_t> blk(p0, s0, true);
      scalar_t R[9];
      for (int64_t c0 = begin; c0 < end; c0 += kTrigBlock) {
        const int64_t m = std::min(kTrigBlock, end - c0);
        blk.fill(c0, m);
        for (int64_t e = 0; e < m; ++e) {
          const int64_t c = c0 + e;
          const scalar_t* w = p0 + c * s0;
          const Rodrigues<scalar_t>& k = blk.k[e];
          const scalar_t* tc = n1 == n0 ? p1 + c * s1 : nullptr;  // t per camera too (the usual case)
          rotation_matrix_with(k, w, R);
          for (int64_t i = c * n0; i < (c + 1) * n0; ++i)
            normalized_jacobians_with_R(k, w, R, tc ? tc : row(p1, s1, n1, i), row(p2, s2, n2, i), o + 2 * i,
                                        jw + 6 * i, jt + 6 * i, jx + 6 * i);
        }
      }
    });
  });
  return {value, J_omega, J_t, J_X};
}

}  // namespace
}  // namespace imgeom

// --- registration ----------------------------------------------------------------------------------

TORCH_LIBRARY(torch_imgeom, m) {
  m.def("sinc(Tensor x) -> Tensor");
  m.def("sinc_backward(Tensor grad, Tensor x) -> Tensor");
  m.def("sinc_jacobians(Tensor x) -> (Tensor, Tensor)");
  for (const char* name : {"parameterize_homogeneous", "deparameterize_homogeneous", "normalize_homogeneous_parameter",
                           "vector_norm"}) {
    const std::string n(name);
    m.def((n + "(Tensor v) -> Tensor").c_str());
    m.def((n + "_backward(Tensor grad, Tensor v) -> Tensor").c_str());
    m.def((n + "_jacobians(Tensor v) -> (Tensor, Tensor)").c_str());
  }
  m.def("project_points(Tensor P, Tensor X) -> Tensor");
  m.def("project_points_backward(Tensor grad, Tensor P, Tensor X) -> (Tensor, Tensor)");
  m.def("project_points_jacobians(Tensor P, Tensor X) -> (Tensor, Tensor, Tensor)");
  m.def("apply_homography(Tensor H, Tensor x) -> Tensor");
  m.def("apply_homography_backward(Tensor grad, Tensor H, Tensor x) -> (Tensor, Tensor)");
  m.def("apply_homography_jacobians(Tensor H, Tensor x) -> (Tensor, Tensor, Tensor)");
  m.def("affine_transform(Tensor A, Tensor t, Tensor v) -> Tensor");
  m.def("affine_transform_backward(Tensor grad, Tensor A, Tensor t, Tensor v) -> (Tensor, Tensor, Tensor)");
  m.def("affine_transform_jacobians(Tensor A, Tensor t, Tensor v) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("rotate_angle_axis(Tensor omega, Tensor v) -> Tensor");
  m.def("rotate_angle_axis_backward(Tensor grad, Tensor omega, Tensor v) -> (Tensor, Tensor)");
  m.def("rotate_angle_axis_jacobians(Tensor omega, Tensor v) -> (Tensor, Tensor, Tensor)");
  m.def("angle_axis_to_rotation_matrix(Tensor omega) -> Tensor");
  m.def("angle_axis_to_rotation_matrix_backward(Tensor grad, Tensor omega) -> Tensor");
  m.def("angle_axis_to_rotation_matrix_jacobians(Tensor omega) -> (Tensor, Tensor)");
  m.def("project_points_normalized(Tensor omega, Tensor t, Tensor X) -> Tensor");
  m.def(
      "project_points_normalized_backward(Tensor grad, Tensor omega, Tensor t, Tensor X) -> (Tensor, Tensor, Tensor)");
  m.def("project_points_normalized_jacobians(Tensor omega, Tensor t, Tensor X) -> (Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) {
  using namespace imgeom;
#define IMGEOM_IMPL(name)                 \
  m.impl(#name, &name);                   \
  m.impl(#name "_backward", &name##_backward); \
  m.impl(#name "_jacobians", &name##_jacobians);
  IMGEOM_IMPL(sinc)
  IMGEOM_IMPL(parameterize_homogeneous)
  IMGEOM_IMPL(deparameterize_homogeneous)
  IMGEOM_IMPL(normalize_homogeneous_parameter)
  IMGEOM_IMPL(vector_norm)
  IMGEOM_IMPL(project_points)
  IMGEOM_IMPL(apply_homography)
  IMGEOM_IMPL(affine_transform)
  IMGEOM_IMPL(rotate_angle_axis)
  IMGEOM_IMPL(angle_axis_to_rotation_matrix)
  IMGEOM_IMPL(project_points_normalized)
#undef IMGEOM_IMPL
}

// `import torch_imgeom._C` loads this library, whose static initializers above register
// the ops with the dispatcher; the module itself is empty (no pybind: Dynamo traces
// torch.ops.torch_imgeom.* through the dispatcher).
extern "C" PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
