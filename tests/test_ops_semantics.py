"""The documented semantics of the homogeneous-vector ops and of dehomogenization."""

from __future__ import annotations

import math

import pytest
import torch
from op_data import CASES_BY_NAME, F64, assert_close_scaled, eps, sample

import torch_imgeom
from torch_imgeom import jacobians

PARAM = CASES_BY_NAME["parameterize_homogeneous"]


def _unit(x):
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)


@pytest.mark.usefixtures("backend")
def test_parameterize_is_scale_and_sign_invariant(dtype, batch):
    (v_bar,) = sample(PARAM, batch, dtype, seed=30)
    v = torch_imgeom.parameterize_homogeneous(v_bar)
    assert (torch.linalg.vector_norm(v.to(F64), dim=-1) <= math.pi * (1 + 2 * eps(dtype))).all()
    for c in (1e-3, 7.0, -1.0, -250.0):
        assert_close_scaled(torch_imgeom.parameterize_homogeneous(c * v_bar), v.to(F64), 8 * eps(dtype), f"c={c}")
    # the parameter describes the sign-flipped unit vector (a >= 0)
    u = _unit(v_bar.to(F64))
    u = torch.where(u[..., :1] < 0, -u, u)
    assert_close_scaled(torch_imgeom.deparameterize_homogeneous(v), u, 16 * eps(dtype), "deparam(param)")


@pytest.mark.usefixtures("backend")
def test_parameterize_jacobian_annihilates_v_bar_and_inverts_deparameterize(dtype, batch):
    (v_bar,) = sample(PARAM, batch, dtype, seed=31)
    _, J = jacobians.parameterize_homogeneous(v_bar)
    Jv = (J.to(F64) @ v_bar.to(F64).unsqueeze(-1)).squeeze(-1)
    scale = torch.linalg.matrix_norm(J.to(F64), ord=2) * torch.linalg.vector_norm(v_bar.to(F64), dim=-1)
    assert (Jv.abs().amax(-1) <= 16 * eps(dtype) * scale).all(), "J v_bar != 0"
    u = _unit(v_bar)
    u = torch.where(u[..., :1] < 0, -u, u)  # for a < 0 the product is -I: deparam(param(u)) = -u
    _, J_u = jacobians.parameterize_homogeneous(u)
    _, J_dep = jacobians.deparameterize_homogeneous(torch_imgeom.parameterize_homogeneous(u))
    eye = torch.eye(3, dtype=F64).expand(*batch, 3, 3)
    assert_close_scaled(J_u.to(F64) @ J_dep.to(F64), eye, 32 * eps(dtype), "J_param(u) J_deparam(v)")


@pytest.mark.usefixtures("backend")
def test_parameterize_at_a_zero_is_pi_and_antipodes_agree(dtype):
    b = torch.tensor([0.6, -0.8], dtype=dtype)
    for a in (0.0, 1e-30):
        v = torch_imgeom.parameterize_homogeneous(torch.cat([torch.tensor([a], dtype=dtype), b]))
        assert_close_scaled(v, math.pi * b.to(F64), 2 * eps(dtype), f"a={a}")
    # (-eps, b) flips to (eps, -b): parameter -pi b, which deparameterizes to -(eps, -b)'s antipode
    v_neg = torch_imgeom.parameterize_homogeneous(torch.cat([torch.tensor([-1e-6], dtype=dtype), b]))
    assert_close_scaled(v_neg, -math.pi * b.to(F64), 4e-6, "a=-1e-6")


@pytest.mark.usefixtures("backend")
def test_deparameterize_is_eq5_and_unit(dtype, batch):
    (v,) = sample(CASES_BY_NAME["deparameterize_homogeneous"], batch, dtype, seed=32)
    v = 2.0 * v  # norms up to ~10: well beyond pi
    out = torch_imgeom.deparameterize_homogeneous(v)
    v64 = v.to(F64)
    theta = torch.linalg.vector_norm(v64, dim=-1, keepdim=True)
    eq5 = torch.cat([torch.cos(theta / 2), torch.sin(theta / 2) / theta * v64], dim=-1)
    assert_close_scaled(out, eq5, 16 * eps(dtype) * (1 + theta), "eq. 5")
    norm = torch.linalg.vector_norm(out.to(F64), dim=-1)
    assert_close_scaled(norm, torch.ones_like(norm), 8 * eps(dtype), "unit norm")


@pytest.mark.usefixtures("backend")
def test_normalize_leaves_small_and_wraps_large(dtype, batch):
    gen = torch.Generator().manual_seed(33)
    direction = _unit(torch.randn((*batch, 3), generator=gen, dtype=F64))
    small = (torch.rand((*batch, 1), generator=gen, dtype=F64) * (math.pi - 1e-3) * direction).to(dtype)
    assert torch.equal(torch_imgeom.normalize_homogeneous_parameter(small), small)
    for turns in (0, 1, 5, 100):
        large = (
            (math.pi + 0.01 + 2 * math.pi * turns + torch.rand((*batch, 1), generator=gen, dtype=F64) * 6.0) * direction
        ).to(dtype)
        wrapped = torch_imgeom.normalize_homogeneous_parameter(large)
        cond = 1.0 + torch.linalg.vector_norm(large.to(F64), dim=-1)
        assert (torch.linalg.vector_norm(wrapped.to(F64), dim=-1) <= math.pi + 8 * eps(dtype) * cond).all()
        before = torch_imgeom.deparameterize_homogeneous(large.to(F64))
        after = torch_imgeom.deparameterize_homogeneous(wrapped.to(F64))
        # changes at most by sign: after = +-before
        sign = torch.where((before * after).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        assert_close_scaled(after, sign * before, 16 * eps(dtype) * cond[..., None], f"turns={turns}")
        torch.testing.assert_close(torch_imgeom.normalize_homogeneous_parameter(wrapped), wrapped)


@pytest.mark.usefixtures("backend")
def test_dehomogenization_is_exact_division(dtype):
    P = torch.eye(3, 4, dtype=dtype)
    X = torch.tensor([[1.0, 0.0, 0.0, 1.0], [0.0, -2.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]], dtype=dtype)  # w = 0
    out = torch_imgeom.project_points(P, X)
    assert out[0, 0] == math.inf and out[1, 1] == -math.inf
    assert torch.isnan(out[0, 1]) and torch.isnan(out[2]).all()  # 0 / 0
    _, J_P, J_X = jacobians.project_points(P, X)
    assert not torch.isfinite(J_X).all() and not torch.isfinite(J_P).all()
    H = torch.eye(3, dtype=dtype)
    assert torch_imgeom.apply_homography(H, torch.tensor([2.0, 1.0, 0.0], dtype=dtype)).isinf().all()
    omega = torch.zeros(3, dtype=dtype)
    t = torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
    assert torch_imgeom.project_points_normalized(omega, t, torch.tensor([1.0, 1.0, 1.0], dtype=dtype)).isinf().all()
    # tiny nonzero w: exactly x / w, with no eps bias
    tiny = torch.finfo(dtype).tiny * 64
    x = torch.tensor([3.0, -1.5, tiny], dtype=dtype)
    expected = x[:2] / x[2]
    assert torch.isfinite(expected).all() or dtype == torch.float32
    assert torch.equal(torch_imgeom.apply_homography(H, x), expected)
    Xw = torch.tensor([0.5, 0.25, 1e-20, 1.0], dtype=dtype)
    assert torch.equal(torch_imgeom.project_points(P, Xw), Xw[:2] / Xw[2])


@pytest.mark.usefixtures("backend")
def test_vector_norm_zero_has_zero_subgradient(dtype):
    v = torch.zeros(2, 4, dtype=dtype, requires_grad=True)
    out = torch_imgeom.vector_norm(v)
    assert torch.equal(out, torch.zeros(2, dtype=dtype))
    (g,) = torch.autograd.grad(out.sum(), v)
    assert torch.equal(g, torch.zeros_like(v))
    _, J = jacobians.vector_norm(v.detach())
    assert J.shape == (2, 1, 4) and torch.equal(J, torch.zeros_like(J))
