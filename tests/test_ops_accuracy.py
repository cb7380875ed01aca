"""Accuracy at the hard inputs: angles 0, 1e-12, 1e-8, 1e-4, 0.1, near pi, 2 pi, 1e3;
parameter norms beyond pi; a -> 1 (b -> 0, b exactly 0); a -> 0; w -> 0 (nonzero).

Two kinds of check:
* float64 against an independent float64 reference (matrix_exp, jacrev of it, a
  pseudo-inverse, central finite differences), within k * eps64 * condition;
* float32 against float64 evaluated on the *same* float32 inputs, within
  K32 * eps32 * condition, where the condition is (1 + angle) for trigonometric
  arguments (the rounding of the angle itself moves sin/cos by eps * angle) and
  1 otherwise. The worst ratios are printed with ``-s`` (see ``WORST``).
"""

from __future__ import annotations

import math

import mpmath
import pytest
import torch
from op_data import F64, REF, assert_close_scaled, eps
from torch.func import jacrev, vmap

import torch_imgeom
from torch_imgeom import jacobians

F32 = torch.float32
#: float32 results stay within K32 * eps32 * condition * (1 + |float64 result|).
K32 = 8.0
WORST: dict[str, float] = {}

ANGLES = [0.0, 1e-12, 1e-8, 1e-4, 0.1, 0.999, 1.0, 1.001, math.pi - 1e-6, math.pi, 2 * math.pi, 1e3]


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    print("\nworst float32-vs-float64 (and float64-vs-reference) error / tolerance:")
    for key, value in sorted(WORST.items()):
        print(f"  {key:60s} {value:.3g}")


def _record(key: str, ratio: float) -> None:
    WORST[key] = max(WORST.get(key, 0.0), ratio)


def _axes(n: int = 4) -> torch.Tensor:
    gen = torch.Generator().manual_seed(20)
    a = torch.randn(n, 3, generator=gen, dtype=F64)
    a = torch.cat([torch.eye(3, dtype=F64), a], dim=0)
    return a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)


def _angle_axis() -> torch.Tensor:
    """(len(ANGLES) * 7, 3) angle-axis vectors, float64."""
    theta = torch.tensor(ANGLES, dtype=F64)
    return (theta[:, None, None] * _axes()[None]).reshape(-1, 3)


def _vectors(n: int) -> torch.Tensor:
    return torch.randn(n, 3, generator=torch.Generator().manual_seed(21), dtype=F64)


def _f32_vs_f64(name: str, fn, inputs32, cond: torch.Tensor | float = 1.0) -> None:
    """fn on float32 inputs against fn on the same inputs in float64 (every output)."""
    out32 = fn(*inputs32)
    out64 = fn(*(x.to(F64) for x in inputs32))
    if isinstance(out32, torch.Tensor):
        out32, out64 = (out32,), (out64,)
    for i, (a, b) in enumerate(zip(out32, out64, strict=True)):
        c = cond if isinstance(cond, float) else cond.reshape(cond.shape + (1,) * (b.dim() - cond.dim()))
        _record(f"{name}[{i}] float32", assert_close_scaled(a, b, K32 * eps(F32) * c, f"{name} output {i} float32"))


# --- rotations -----------------------------------------------------------------------


@pytest.mark.usefixtures("backend")
def test_rotation_values_and_jacobians_at_edge_angles():
    omega = _angle_axis()
    v = _vectors(omega.shape[0])
    theta = torch.linalg.vector_norm(omega, dim=-1)
    cond = 1.0 + theta
    R_ref = REF.rotation_matrix(omega)
    R, J = jacobians.angle_axis_to_rotation_matrix(omega)
    _record("rotation_matrix float64", assert_close_scaled(R, R_ref, 16 * eps(F64) * cond[:, None, None], "R"))
    J_ref = vmap(jacrev(REF.rotation_matrix))(omega).reshape(-1, 9, 3)
    _record("rotation_matrix J float64", assert_close_scaled(J, J_ref, 64 * eps(F64) * cond[:, None, None], "J_R"))
    rv, J_omega, J_v = jacobians.rotate_angle_axis(omega, v)
    ref_rv = REF.rotate_angle_axis(omega, v)
    _record("rotate float64", assert_close_scaled(rv, ref_rv, 16 * eps(F64) * cond[:, None], "rotate"))
    Jo_ref, Jv_ref = vmap(jacrev(REF.rotate_angle_axis, argnums=(0, 1)))(omega, v)
    _record("rotate J_omega float64", assert_close_scaled(J_omega, Jo_ref, 64 * eps(F64) * cond[:, None, None], "Jo"))
    assert_close_scaled(J_v, Jv_ref, 16 * eps(F64) * cond[:, None, None], "J_v")
    torch.testing.assert_close(torch_imgeom.rotate_angle_axis(omega, v), rv, rtol=0, atol=0)


@pytest.mark.usefixtures("backend")
def test_rotation_float32_against_float64_at_edge_angles():
    omega32 = _angle_axis().to(F32)
    v32 = _vectors(omega32.shape[0]).to(F32)
    cond = 1.0 + torch.linalg.vector_norm(omega32.to(F64), dim=-1)
    _f32_vs_f64("angle_axis_to_rotation_matrix", jacobians.angle_axis_to_rotation_matrix, (omega32,), cond)
    _f32_vs_f64("rotate_angle_axis", jacobians.rotate_angle_axis, (omega32, v32), cond)
    t = torch.tensor([0.1, -0.2, 4.0], dtype=F32).expand_as(v32)
    X = (0.3 * v32).contiguous()
    _f32_vs_f64("project_points_normalized", jacobians.project_points_normalized, (omega32, t, X), cond)


@pytest.mark.usefixtures("backend")
def test_rotation_is_exact_at_zero_and_tiny_angles(dtype):
    # R(0) = I exactly, J_omega(0) = [-v]_x exactly; at 1e-12 first order is exact in float.
    v = torch.tensor([1.0, -2.0, 0.5], dtype=dtype)
    R = torch_imgeom.angle_axis_to_rotation_matrix(torch.zeros(3, dtype=dtype))
    assert torch.equal(R, torch.eye(3, dtype=dtype))
    _, J_omega, _ = jacobians.rotate_angle_axis(torch.zeros(3, dtype=dtype), v)
    assert torch.equal(J_omega, REF.skew(-v))
    w = torch.tensor([1e-12, 0.0, 0.0], dtype=dtype)
    out = torch_imgeom.rotate_angle_axis(w, v)
    expected = v.to(F64) + torch.linalg.cross(w.to(F64), v.to(F64))
    assert_close_scaled(out, expected, 2 * eps(dtype), "rotation by 1e-12")
    assert out[2] != v[2] or dtype == torch.float32  # the 1e-12 * -2 change is representable in float64


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-4, 1.0, math.pi, 2 * math.pi, 1e3])
def test_rotation_gradcheck_at_edge_angles(angle):
    axis = torch.tensor([[0.6, -0.48, 0.64], [0.0, 0.0, 1.0]], dtype=F64)
    omega = (angle * axis).requires_grad_(True)
    v = torch.tensor([[1.0, 2.0, -0.5], [0.3, -1.0, 2.0]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(torch_imgeom.rotate_angle_axis, (omega, v), fast_mode=False)
    assert torch.autograd.gradgradcheck(torch_imgeom.rotate_angle_axis, (omega, v), fast_mode=False)
    assert torch.autograd.gradcheck(torch_imgeom.angle_axis_to_rotation_matrix, (omega,), fast_mode=False)
    assert torch.autograd.gradgradcheck(torch_imgeom.angle_axis_to_rotation_matrix, (omega,), fast_mode=False)


# --- sinc ------------------------------------------------------------------------------

SINC_X = [0.0, 1e-12, -1e-8, 1e-4, 0.1, 0.5, 0.999, 1.0, 1.001, math.pi, -2 * math.pi, 10.0, 1e3, 1e6]


def _mp_sinc(x: float) -> tuple[float, float]:
    """sinc and sinc' at 50 digits (mpmath), rounded to float64."""
    with mpmath.workdps(50):
        y = mpmath.mpf(x)
        if y == 0:
            return 1.0, 0.0
        return float(mpmath.sin(y) / y), float((y * mpmath.cos(y) - mpmath.sin(y)) / (y * y))


@pytest.mark.usefixtures("backend")
def test_sinc_at_edge_inputs():
    x = torch.tensor(SINC_X, dtype=F64)
    value, deriv = jacobians.sinc(x)
    # Independent float64 reference: mpmath at 50 digits. (torch.sinc's own autograd
    # derivative, (cos(pi x) - sinc(x)) / x, cancels near 0 and is no reference there.)
    ref, ref_d = (torch.tensor(c, dtype=F64) for c in zip(*(_mp_sinc(t) for t in SINC_X), strict=True))
    _record("sinc float64", assert_close_scaled(value, ref, 2 * eps(F64), "sinc"))
    _record("sinc' float64", assert_close_scaled(deriv, ref_d, 4 * eps(F64), "sinc'"))
    assert value[0] == 1.0 and deriv[0] == 0.0
    # relative accuracy of sinc' near 0, where it is ~ -x / 3: not just absolute
    small = x.abs() < 1e-3
    torch.testing.assert_close(deriv[small], ref_d[small], rtol=4 * eps(F64), atol=0)
    # torch.sinc agrees on the value (where x / pi * pi is exact enough)
    torch.testing.assert_close(value[:-1], torch.sinc(x[:-1] / math.pi), rtol=0, atol=16 * eps(F64))
    _f32_vs_f64("sinc", jacobians.sinc, (x.to(F32),), 1.0 + x.abs())


@pytest.mark.usefixtures("backend")
def test_sinc_gradcheck_across_the_series_switch():
    x = torch.tensor([0.0, 1e-8, 0.99999, 1.0, 1.00001, 3.0], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(torch_imgeom.sinc, (x,), fast_mode=False)
    assert torch.autograd.gradgradcheck(torch_imgeom.sinc, (x,), fast_mode=False)


# --- homogeneous parameterization ---------------------------------------------------


def _param_edge_inputs(n: int) -> torch.Tensor:
    """Unit-and-scaled vectors with a -> 1 (b = 0 exactly included), a -> 0, a < 0."""
    gen = torch.Generator().manual_seed(22)
    d = torch.randn(1, n - 1, generator=gen, dtype=F64)
    d = d / torch.linalg.vector_norm(d)
    rows = []
    for b_norm in [0.0, 1e-12, 1e-8, 1e-4, 0.1, 1.0, 10.0, 1e4, 1e8]:
        rows.append(torch.cat([torch.ones(1, 1, dtype=F64), b_norm * d], dim=-1))
    rows.append(torch.cat([torch.full((1, 1), 1e-8, dtype=F64), d], dim=-1))  # a -> 0+
    rows.append(torch.cat([torch.full((1, 1), -1e-8, dtype=F64), d], dim=-1))  # a -> 0-
    rows.append(torch.cat([torch.full((1, 1), -0.7, dtype=F64), 0.3 * d], dim=-1))  # sign flip
    rows.append(torch.cat([torch.full((1, 1), -1.0, dtype=F64), 0.0 * d], dim=-1))  # b = 0, a < 0
    base = torch.cat(rows, dim=0)
    return torch.cat([base, 1e-3 * base, 1e3 * base], dim=0)


def _param_reference_value(v_bar: torch.Tensor) -> torch.Tensor:
    """2 atan2(||b||, a) b / ||b|| in float64, a different formula from eq. 3 (0 at b = 0)."""
    s = torch.where(v_bar[..., :1] < 0, -1.0, 1.0)
    a, b = s * v_bar[..., :1], s * v_bar[..., 1:]
    nb = torch.linalg.vector_norm(b, dim=-1, keepdim=True)
    return torch.where(nb > 0, 2 * torch.atan2(nb, a) * b / torch.where(nb > 0, nb, 1.0), torch.zeros_like(b))


def _param_reference_jacobian(v_bar: torch.Tensor) -> torch.Tensor:
    """J = s * pinv(J_deparam(v)) / rho: the unique left inverse of eq. 5's Jacobian that
    annihilates v_bar, with J_deparam by jacrev of the matrix_exp reference. Defined at b = 0."""
    s = torch.where(v_bar[..., :1] < 0, -1.0, 1.0)
    rho = torch.linalg.vector_norm(v_bar, dim=-1, keepdim=True)
    v = _param_reference_value(v_bar)
    J_dep = vmap(jacrev(REF.deparameterize_homogeneous))(v)
    return (s / rho).unsqueeze(-1) * torch.linalg.pinv(J_dep)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("n", [2, 3, 4])
def test_parameterize_at_edge_inputs(n):
    v_bar = _param_edge_inputs(n)
    value, J = jacobians.parameterize_homogeneous(v_bar)
    _record("parameterize float64", assert_close_scaled(value, _param_reference_value(v_bar), 8 * eps(F64), "value"))
    J_ref = _param_reference_jacobian(v_bar)
    rho = torch.linalg.vector_norm(v_bar, dim=-1)[:, None, None]
    # J scales as 1 / rho: compare rho * J
    _record("parameterize J float64", assert_close_scaled(rho * J, rho * J_ref, 64 * eps(F64), "J vs pinv"))
    assert (torch.linalg.vector_norm(value, dim=-1) <= math.pi * (1 + eps(F64))).all()
    # against jacrev of the acos reference where it is defined (b != 0, and not so close
    # to a = 1 that acos loses its accuracy)
    b_norm = torch.linalg.vector_norm(v_bar[:, 1:], dim=-1) / torch.linalg.vector_norm(v_bar, dim=-1)
    ok = b_norm > 1e-3
    J_acos = vmap(jacrev(REF.parameterize_homogeneous))(v_bar[ok])
    assert_close_scaled(rho[ok] * J[ok], rho[ok] * J_acos, 1e4 * eps(F64), "J vs acos reference")

    # float32 against float64 on the same inputs
    # J scales as 1 / ||v_bar||: compare the scale-free rho * J
    def scale_free(x):
        value, J = jacobians.parameterize_homogeneous(x)
        return value, torch.linalg.vector_norm(x.to(F64), dim=-1)[:, None, None] * J.to(F64)

    _f32_vs_f64("parameterize_homogeneous", scale_free, (v_bar.to(F32),))


@pytest.mark.usefixtures("backend")
def test_parameterize_at_b_zero_against_central_differences():
    for n in (2, 4):
        v_bar = torch.zeros(n, dtype=F64)
        v_bar[0] = 1.0
        for scale in (1.0, -2.5):
            x = scale * v_bar
            _, J = jacobians.parameterize_homogeneous(x)
            h = 1e-6
            fd = torch.stack(
                [
                    (
                        torch_imgeom.parameterize_homogeneous(x + h * e)
                        - torch_imgeom.parameterize_homogeneous(x - h * e)
                    )
                    / (2 * h)
                    for e in torch.eye(n, dtype=F64)
                ],
                dim=-1,
            )
            torch.testing.assert_close(J, fd, rtol=0, atol=1e-8)
            expected = torch.cat([torch.zeros(n - 1, 1, dtype=F64), 2 / scale * torch.eye(n - 1, dtype=F64)], dim=-1)
            torch.testing.assert_close(J, expected, rtol=0, atol=4 * eps(F64))


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("b_norm", [0.0, 1e-8, 1e-4, 1.0])
def test_parameterize_gradcheck_near_a_one(b_norm):
    d = torch.tensor([0.6, 0.0, -0.8], dtype=F64)
    v_bar = torch.stack(
        [
            torch.cat([torch.ones(1, dtype=F64), b_norm * d]),
            torch.cat([torch.full((1,), 2.0, dtype=F64), b_norm * d.flip(0)]),
        ]
    )
    v_bar.requires_grad_(True)
    assert torch.autograd.gradcheck(torch_imgeom.parameterize_homogeneous, (v_bar,), fast_mode=False)
    assert torch.autograd.gradgradcheck(torch_imgeom.parameterize_homogeneous, (v_bar,), fast_mode=False)


DEPARAM_NORMS = [0.0, 1e-12, 1e-8, 1e-4, 0.1, 1.999, 2.0, 2.001, math.pi - 1e-6, math.pi, 2 * math.pi, 5.0, 1e3]


def _deparam_edge_inputs() -> torch.Tensor:
    norms = torch.tensor(DEPARAM_NORMS, dtype=F64)
    return (norms[:, None, None] * _axes()[None]).reshape(-1, 3)


@pytest.mark.usefixtures("backend")
def test_deparameterize_at_edge_inputs():
    v = _deparam_edge_inputs()
    cond = 1.0 + torch.linalg.vector_norm(v, dim=-1)
    value, J = jacobians.deparameterize_homogeneous(v)
    ref = REF.deparameterize_homogeneous(v)
    _record("deparameterize float64", assert_close_scaled(value, ref, 16 * eps(F64) * cond[:, None], "value"))
    J_ref = vmap(jacrev(REF.deparameterize_homogeneous))(v)
    _record("deparameterize J float64", assert_close_scaled(J, J_ref, 64 * eps(F64) * cond[:, None, None], "J"))
    torch.testing.assert_close(torch.linalg.vector_norm(value, dim=-1), torch.ones(v.shape[0], dtype=F64))
    _f32_vs_f64("deparameterize_homogeneous", jacobians.deparameterize_homogeneous, (v.to(F32),), cond)


@pytest.mark.usefixtures("backend")
def test_deparameterize_gradcheck_at_edges():
    v = torch.tensor(
        [[0.0, 0.0, 0.0], [1e-8, 0.0, -1e-8], [0.0, math.pi, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 7.0]], dtype=F64
    )
    v.requires_grad_(True)
    assert torch.autograd.gradcheck(torch_imgeom.deparameterize_homogeneous, (v,), fast_mode=False)
    assert torch.autograd.gradgradcheck(torch_imgeom.deparameterize_homogeneous, (v,), fast_mode=False)


WRAP_NORMS = [0.0, 1e-8, 1.0, math.pi - 1e-6, math.pi + 1e-6, 4.0, 2 * math.pi, 3 * math.pi + 0.5, 10.0, 100.0, 1e3]


@pytest.mark.usefixtures("backend")
def test_normalize_at_edge_inputs():
    norms = torch.tensor(WRAP_NORMS, dtype=F64)
    v = (norms[:, None, None] * _axes()[None]).reshape(-1, 3)
    cond = 1.0 + torch.linalg.vector_norm(v, dim=-1)
    value, J = jacobians.normalize_homogeneous_parameter(v)
    ref = REF.normalize_homogeneous_parameter(v)
    _record("normalize float64", assert_close_scaled(value, ref, 8 * eps(F64) * cond[:, None], "value"))
    nonzero = torch.linalg.vector_norm(v, dim=-1) > 0  # the reference's gradient is nan at 0
    J_ref = vmap(jacrev(REF.normalize_homogeneous_parameter))(v[nonzero])
    ratio = assert_close_scaled(J[nonzero], J_ref, 16 * eps(F64) * cond[nonzero, None, None], "J")
    _record("normalize J float64", ratio)
    assert torch.equal(J[~nonzero], torch.eye(3, dtype=F64).expand_as(J[~nonzero]))
    assert torch.equal(value[~nonzero], v[~nonzero])
    _f32_vs_f64("normalize_homogeneous_parameter", jacobians.normalize_homogeneous_parameter, (v.to(F32),), cond)


# --- projective maps with w near 0 -----------------------------------------------------


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("w", [1e-3, -1e-6, 1e-12])
def test_projection_with_small_w(w, dtype):
    P = torch.tensor([[1.0, 0.0, 0.0, 0.5], [0.0, 2.0, 0.0, -0.5], [0.0, 0.0, 1.0, 0.0]], dtype=dtype)
    X = torch.tensor([[0.3, -0.7, w, 1.0], [1.5, 0.2, 2 * w, 1.0]], dtype=dtype)
    value, J_P, J_X = jacobians.project_points(P, X)
    ref = REF.project_points(P.to(F64), X.to(F64))
    # relative accuracy: the value is x / w, exact division
    _record(f"project_points small w {dtype}", assert_close_scaled(value, ref, 4 * eps(dtype), "value"))
    Jr_P, Jr_X = jacrev(REF.project_points, argnums=(0, 1))(P.to(F64), X.to(F64))
    idx = torch.arange(2)
    Jr_P = Jr_P.reshape(2, 2, 12)  # P is shared by both points
    Jr_X = Jr_X[idx, :, idx]
    assert_close_scaled(J_P, Jr_P, 8 * eps(dtype), "J_P")
    assert_close_scaled(J_X, Jr_X, 8 * eps(dtype), "J_X")
    H = torch.tensor([[1.0, 0.2, 0.0], [0.0, 1.0, 0.3], [0.0, 0.0, 1.0]], dtype=dtype)
    x = torch.tensor([0.4, -0.2, w], dtype=dtype)
    assert_close_scaled(
        torch_imgeom.apply_homography(H, x), REF.apply_homography(H.to(F64), x.to(F64)), 4 * eps(dtype), "H"
    )
