"""Each test proves one entry of docs/errata.md: the seed's formula as printed, measured
against an independent reference, and this library's correction measured the same way."""

import math

import pytest
import torch
from op_data import REF

import torch_imgeom
from torch_imgeom import jacobians

F64 = torch.float64


def _jacrev_deparameterize(v):
    return torch.func.jacrev(REF.deparameterize_homogeneous)(v)


@pytest.mark.usefixtures("backend")
def test_erratum_row_major_matrix_layout():
    """Notation: a = vec(A^T), A's rows stacked (the printed LaTeX is damaged)."""
    A = torch.randn(2, 3, dtype=F64)
    t = torch.randn(2, dtype=F64)
    v = torch.randn(3, dtype=F64)
    _, jac_A, _, _ = jacobians.affine_transform(A, t, v)
    expected = torch.func.jacrev(REF.affine_transform)(A, t, v).reshape(2, 6)  # row-major flatten of A
    torch.testing.assert_close(jac_A, expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(jac_A, torch.kron(torch.eye(2, dtype=F64), v.unsqueeze(0)), rtol=0, atol=0)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("norm", [0.5, 1.0, 3.0, 5.0])  # not 2: sin(1) = sinc(1)
def test_erratum_deparameterization_jacobian_sinc_not_sin(norm):
    """Eq. 6: db/dv = sinc(|v|/2)/2 I + ..., the seed prints sin(|v|/2)/2 I."""
    v = torch.nn.functional.normalize(torch.randn(3, dtype=F64), dim=0) * norm
    theta = v.norm()
    half = theta / 2
    dsinc_half = torch.cos(half) / half - torch.sin(half) / half**2
    vvT = torch.outer(v, v)
    printed = torch.sin(half) / 2 * torch.eye(3, dtype=F64) + dsinc_half / (4 * theta) * vvT
    corrected = torch.sin(half) / half / 2 * torch.eye(3, dtype=F64) + dsinc_half / (4 * theta) * vvT
    expected = _jacrev_deparameterize(v)[1:]
    assert (printed - expected).abs().max() > 0.05  # the printed formula is wrong by O(1)
    torch.testing.assert_close(corrected, expected, rtol=0, atol=1e-14)
    _, jac = jacobians.deparameterize_homogeneous(v)
    torch.testing.assert_close(jac[1:], expected, rtol=0, atol=1e-14)


@pytest.mark.usefixtures("backend")
def test_erratum_deparameterization_a_is_nonnegative_only_within_pi():
    """Eq. 5 says a is nonnegative; a = cos(|v|/2) < 0 once |v| > pi, until eq. 4 wraps v."""
    v = torch.tensor([0.0, 4.0, 0.0], dtype=F64)
    v_bar = torch_imgeom.deparameterize_homogeneous(v)
    assert v_bar[0] < 0
    wrapped = torch_imgeom.normalize_homogeneous_parameter(v)
    w_bar = torch_imgeom.deparameterize_homogeneous(wrapped)
    assert w_bar[0] >= 0
    torch.testing.assert_close(w_bar, -v_bar, rtol=0, atol=1e-15)  # the same point, up to sign


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("x", [1e-4, 1e-6, 1e-8])
def test_erratum_sinc_derivative_cancels_near_zero(x):
    """Eq. 2 is exact but, evaluated as printed, loses ~log10(1/x^2) digits near 0."""
    xt = torch.tensor(x, dtype=F64)
    exact = -x / 3 + x**3 / 30 - x**5 / 840  # series; the next term is below 1e-30 here
    printed = (torch.cos(xt) / xt - torch.sin(xt) / xt**2).item()
    ours = jacobians.sinc(xt)[1].item()
    eps = torch.finfo(F64).eps
    assert abs(printed - exact) / abs(exact) > 1e3 * eps
    assert abs(ours - exact) / abs(exact) <= 2 * eps


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("theta", [1e-6, 1e-4, 1e-2])
def test_erratum_rotation_first_order_branch_is_inaccurate(theta):
    """Eqs. 16-17 switch to v + w x v, J = [-v]_x 'if theta is nearly 0': that Jacobian is off
    by O(theta), far above rounding, at any threshold where the closed form is still usable."""
    omega = torch.nn.functional.normalize(torch.randn(3, dtype=F64), dim=0) * theta
    v = torch.randn(3, dtype=F64)
    expected = torch.func.jacrev(REF.rotate_angle_axis)(omega, v)
    first_order = REF.skew(-v)
    scale = v.norm().item()
    assert (first_order - expected).abs().max().item() > 0.1 * theta * scale
    _, jac_omega, _ = jacobians.rotate_angle_axis(omega, v)
    assert (jac_omega - expected).abs().max().item() <= 8 * torch.finfo(F64).eps * scale


@pytest.mark.usefixtures("backend")
def test_erratum_rotation_closed_form_cancels_in_float32():
    """The 'otherwise' branch's s = (1 - cos t)/t^2 cancels: float32 gives s = 0 at t = 1e-4.
    Written as sinc(t/2)^2 / 2 it is exact; the rotation Jacobian stays within ulps."""
    theta = torch.tensor(1e-4, dtype=torch.float32)
    assert ((1 - torch.cos(theta)) / theta**2).item() == 0.0  # true value ~0.5
    omega64 = torch.tensor([0.0, 0.0, 1e-4], dtype=F64)
    v64 = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    _, j64, _ = jacobians.rotate_angle_axis(omega64, v64)
    _, j32, _ = jacobians.rotate_angle_axis(omega64.float(), v64.float())
    err = (j32.double() - j64).abs().max().item()
    assert err <= 4 * torch.finfo(torch.float32).eps * j64.abs().max().item()


@pytest.mark.usefixtures("backend")
def test_erratum_parameterization_acos_is_singular_at_a_one():
    """Eq. 3 through acos has an infinite derivative at a = 1 (b = 0), where the map is smooth;
    and it needs |v_bar| = 1 and a >= 0, which the text leaves implicit."""
    v_bar = torch.tensor([1.0, 0.0, 0.0], dtype=F64, requires_grad=True)
    a, b = v_bar[0], v_bar[1:]
    printed = 2.0 / REF.sinc(torch.acos(a)) * b
    (grad,) = torch.autograd.grad(printed.sum(), v_bar)
    assert not torch.isfinite(grad).all()
    _, jac = jacobians.parameterize_homogeneous(v_bar.detach())
    step = 1e-6
    fd = torch.stack(
        [
            (
                torch_imgeom.parameterize_homogeneous(v_bar.detach() + step * e)
                - torch_imgeom.parameterize_homogeneous(v_bar.detach() - step * e)
            )
            / (2 * step)
            for e in torch.eye(3, dtype=F64)
        ],
        dim=-1,
    )
    torch.testing.assert_close(jac, fd, rtol=0, atol=1e-9)
    # Unit norm and sign are handled: a < 0 input and scaled input give the same parameters.
    w = torch.tensor([-2.0, 0.3, -0.4], dtype=F64)
    torch.testing.assert_close(
        torch_imgeom.parameterize_homogeneous(w), torch_imgeom.parameterize_homogeneous(-w / 7.0), rtol=0, atol=1e-15
    )
    assert torch_imgeom.parameterize_homogeneous(w).norm() <= math.pi


@pytest.mark.usefixtures("backend")
def test_erratum_norm_jacobian_at_zero():
    """Eq. 14 divides by |v|; at v = 0 this library returns the zero subgradient, which is
    also what central differences give there."""
    v = torch.zeros(3, dtype=F64)
    _, jac = jacobians.vector_norm(v)
    assert torch.equal(jac, torch.zeros(1, 3, dtype=F64))
    step = 1e-7
    fd = torch.stack(
        [
            (torch.linalg.vector_norm(step * e) - torch.linalg.vector_norm(-step * e)) / (2 * step)
            for e in torch.eye(3, dtype=F64)
        ]
    )
    torch.testing.assert_close(jac[0], fd, rtol=0, atol=0)
