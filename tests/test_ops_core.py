"""Every core op against its plain-autograd reference: values, explicit Jacobians, the
custom backward, gradcheck/gradgradcheck, torch.func, broadcasting, needs_input_grad
subsets and empty batches. Parametrized over op, dtype, batch shape and backend.

Tolerances: results are compared with the float64 reference evaluated on the same
(rounded) inputs, within ``k * eps(dtype) * (1 + |ref|)``; ``k`` is the op's condition
factor (``OpCase.k32``, measured on these well-conditioned samplers; the worst observed
ratios are in the report of test_ops_accuracy).
"""

from __future__ import annotations

import itertools

import pytest
import torch
from op_data import (
    CASES,
    CASES_BY_NAME,
    F64,
    MULTI_INPUT,
    OpCase,
    assert_close_scaled,
    batch_of,
    eps,
    reference_grads,
    reference_jacobians,
    sample,
)
from torch.func import jacfwd, jacrev, vmap

ids = [c.name for c in CASES]


def tol(case: OpCase, dtype: torch.dtype) -> float:
    # float64: the reference (matrix_exp, acos, ...) has its own few-ulp error.
    return (case.k32 if dtype == torch.float32 else case.k64) * eps(dtype)


def jt_g(case: OpCase, jacs: tuple[torch.Tensor, ...], g: torch.Tensor, inputs) -> tuple[torch.Tensor, ...]:
    """J_i^T g reduced to each input's own shape."""
    batch = batch_of(case, inputs)
    if case.elementwise:
        return ((jacs[0] * g).sum_to_size(inputs[0].shape),)
    gf = g.reshape(*batch, case.out_dim)
    out = []
    for i, (J, x) in enumerate(zip(jacs, inputs, strict=True)):
        full = (J.transpose(-1, -2) @ gf.unsqueeze(-1)).squeeze(-1).reshape(*batch, *case.tails[i])
        out.append(full.sum_to_size(x.shape))
    return tuple(out)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=ids)
def test_value_matches_reference(case, dtype, batch):
    inputs = sample(case, batch, dtype)
    out = case.fn(*inputs)
    assert out.dtype == dtype
    assert out.shape == (*batch, *case.out_tail)
    expected = case.ref(*(x.to(F64) for x in inputs))
    assert_close_scaled(out, expected, tol(case, dtype), case.name)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=ids)
def test_jacobians_match_jacrev_of_reference(case, dtype, batch):
    inputs = sample(case, batch, dtype, seed=1)
    value, *jacs = case.jac(*inputs)
    ref_value, *ref_jacs = reference_jacobians(case, inputs)
    # documented shapes, exactly
    assert value.shape == (*batch, *case.out_tail)
    assert len(jacs) == case.arity
    for i, J in enumerate(jacs):
        expected_shape = batch if case.elementwise else (*batch, case.out_dim, case.in_dim(i))
        assert J.shape == expected_shape, f"J_{i}: {tuple(J.shape)} != {expected_shape}"
        assert J.dtype == dtype
    assert_close_scaled(value, ref_value, tol(case, dtype), "value")
    for i, (J, R) in enumerate(zip(jacs, ref_jacs, strict=True)):
        assert_close_scaled(J, R, 4 * tol(case, dtype), f"{case.name} J_{i}")


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=ids)
def test_backward_matches_reference_and_jacobian_transpose(case, dtype, batch):
    inputs = tuple(x.requires_grad_(True) for x in sample(case, batch, dtype, seed=2))
    out = case.fn(*inputs)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(3), dtype=F64).to(dtype)
    grads = torch.autograd.grad(out, inputs, g)
    expected = reference_grads(case, inputs, g)
    _, *jacs = case.jac(*(x.detach().to(F64) for x in inputs))
    via_jt = jt_g(case, tuple(jacs), g.to(F64), inputs)
    for i, (gr, e, j) in enumerate(zip(grads, expected, via_jt, strict=True)):
        assert gr.shape == inputs[i].shape and gr.dtype == dtype
        assert_close_scaled(gr, e, 4 * tol(case, dtype), f"{case.name} grad {i} vs autograd of reference")
        assert_close_scaled(gr, j, 4 * tol(case, dtype), f"{case.name} grad {i} vs J^T g")


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=ids)
def test_gradcheck_and_gradgradcheck(case):
    inputs = tuple(x.requires_grad_(True) for x in sample(case, (2,), F64, seed=4))
    assert torch.autograd.gradcheck(
        case.fn,
        inputs,
        fast_mode=False,
        check_forward_ad=True,
        check_batched_grad=True,
        check_batched_forward_grad=True,
    )
    assert torch.autograd.gradgradcheck(case.fn, inputs, fast_mode=False, check_batched_grad=True)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=ids)
def test_torch_func_vmap_jacrev_jacfwd(case):
    inputs = sample(case, (4,), F64, seed=5)
    argnums = tuple(range(case.arity))
    # vmap through the op equals the batched call
    torch.testing.assert_close(vmap(case.fn)(*inputs), case.fn(*inputs), rtol=0, atol=0)
    _, *ref_jacs = reference_jacobians(case, inputs)
    for transform in (jacrev, jacfwd):
        jacs = vmap(transform(case.fn, argnums=argnums))(*inputs)
        for i, (J, R) in enumerate(zip(jacs, ref_jacs, strict=True)):
            J = J.reshape(R.shape)
            assert_close_scaled(J, R, 256 * eps(F64), f"{case.name} {transform.__name__} J_{i}")
    # unbatched jacrev/jacfwd of one sample
    one = tuple(x[0] for x in inputs)
    for transform in (jacrev, jacfwd):
        jacs = transform(case.fn, argnums=argnums)(*one)
        for i, (J, R) in enumerate(zip(jacs, ref_jacs, strict=True)):
            assert_close_scaled(J.reshape(R[0].shape), R[0], 256 * eps(F64), f"{transform.__name__} sample J_{i}")


def _broadcast_params():
    return [
        pytest.param(c, b, id=f"{c.name}-" + "-".join("x".join(map(str, s)) or "scalar" for s in b))
        for c in CASES
        for b in c.broadcasts
    ]


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize(("case", "batches"), _broadcast_params())
def test_broadcasting_shapes_and_gradient_reduction(case, batches, dtype):
    inputs = tuple(x.requires_grad_(True) for x in sample(case, batches, dtype, seed=6))
    batch = torch.broadcast_shapes(*batches)
    out = case.fn(*inputs)
    assert out.shape == (*batch, *case.out_tail)
    assert_close_scaled(out, case.ref(*(x.detach().to(F64) for x in inputs)), tol(case, dtype), "value")
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(7), dtype=F64).to(dtype)
    grads = torch.autograd.grad(out, inputs, g)
    expected = reference_grads(case, inputs, g)
    for i, (gr, e) in enumerate(zip(grads, expected, strict=True)):
        assert gr.shape == inputs[i].shape, f"grad {i} has shape {tuple(gr.shape)}, input {tuple(inputs[i].shape)}"
        assert_close_scaled(gr, e, 4 * tol(case, dtype), f"grad {i}")
    value, *jacs = case.jac(*(x.detach() for x in inputs))
    assert value.shape == (*batch, *case.out_tail)
    _, *ref_jacs = reference_jacobians(case, inputs)
    for i, (J, R) in enumerate(zip(jacs, ref_jacs, strict=True)):
        assert J.shape == (*batch, case.out_dim, case.in_dim(i))
        assert_close_scaled(J, R, 4 * tol(case, dtype), f"J_{i}")


@pytest.mark.usefixtures("backend")
def test_broadcasting_one_camera_many_points(dtype):
    """One camera (B, 1, 3, 4) with points (B, N, 4); one rotation with many points."""
    B, N = 3, 8
    P, X = sample(CASES_BY_NAME["project_points"], [(B, 1), (B, N)], dtype, seed=8)
    assert P.shape == (B, 1, 3, 4) and X.shape == (B, N, 4)
    P.requires_grad_(True)
    out = CASES_BY_NAME["project_points"].fn(P, X)
    assert out.shape == (B, N, 2)
    (gP,) = torch.autograd.grad(out.sum(), P)
    assert gP.shape == P.shape
    (eP,) = torch.autograd.grad(CASES_BY_NAME["project_points"].ref(P.to(F64), X.to(F64)).sum(), P)
    assert_close_scaled(gP, eP, 64 * eps(dtype), "grad P")
    case = next(c for c in CASES if c.name == "rotate_angle_axis")
    omega, v = sample(case, [(), (N,)], dtype, seed=9)
    out = case.fn(omega, v)
    assert out.shape == (N, 3)
    R = torch.linalg.matrix_exp(_skew64(omega))
    assert_close_scaled(out, (R @ v.to(F64).T).T, 32 * eps(dtype), "one rotation, many points")


def _skew64(w):
    from op_data import REF

    skew = REF.skew

    return skew(w.to(F64))


def _subset_params():
    out = []
    for c in MULTI_INPUT:
        for r in range(1, c.arity):
            for subset in itertools.combinations(range(c.arity), r):
                out.append(pytest.param(c, subset, id=f"{c.name}-{'_'.join(map(str, subset))}"))
    return out


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize(("case", "subset"), _subset_params())
def test_needs_input_grad_subsets(case, subset):
    inputs = sample(case, (3,), F64, seed=10)
    inputs = tuple(x.requires_grad_(i in subset) for i, x in enumerate(inputs))
    out = case.fn(*inputs)
    assert out.requires_grad
    wanted = [inputs[i] for i in subset]
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(11), dtype=F64)
    grads = torch.autograd.grad(out, wanted, g)
    expected = reference_grads(case, inputs, g)
    for i, gr in zip(subset, grads, strict=True):
        assert_close_scaled(gr, expected[i], 256 * eps(F64), f"grad {i}")
    # .backward() leaves no .grad on the inputs that did not ask for one
    case.fn(*inputs).backward(g)
    for i, x in enumerate(inputs):
        assert (x.grad is not None) == (i in subset)
    # and gradgradcheck works with only that subset differentiable
    # (fast mode: random projections u^T J v; the full matrices of all inputs: test_gradcheck_and_gradgradcheck)
    assert torch.autograd.gradgradcheck(lambda *w: case.fn(*_fill(inputs, subset, w)), wanted, fast_mode=True)


def _fill(inputs, subset, wanted):
    xs = list(x.detach() for x in inputs)
    for i, w in zip(subset, wanted, strict=True):
        xs[i] = w
    return xs


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=ids)
def test_no_input_requires_grad(case):
    out = case.fn(*sample(case, (2,), F64))
    assert not out.requires_grad, case.name


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=ids)
def test_empty_batch(case, dtype):
    inputs = tuple(x.requires_grad_(True) for x in sample(case, (0,), dtype))
    out = case.fn(*inputs)
    assert out.shape == (0, *case.out_tail)
    grads = torch.autograd.grad(out, inputs, torch.zeros_like(out))
    assert all(g.shape == x.shape for g, x in zip(grads, inputs, strict=True))
    value, *jacs = case.jac(*(x.detach() for x in inputs))
    assert value.shape == (0, *case.out_tail)
    for i, J in enumerate(jacs):
        assert J.shape == ((0,) if case.elementwise else (0, case.out_dim, case.in_dim(i)))
    # one argument empty and another broadcast
    if case.arity > 1:
        mixed = sample(case, [(0,) if i == case.arity - 1 else () for i in range(case.arity)], dtype)
        assert case.fn(*mixed).shape == (0, *case.out_tail)
