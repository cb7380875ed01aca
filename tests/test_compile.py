"""torch.compile(fullgraph=True) of a loss that uses every op: same values and gradients as
eager, on each backend (the C++ ops through their fake kernels and registered autograd, the
torch path through the jvp-free twin of each autograd.Function)."""

import torch
from ops_cases import CASES, sample

import torch_imgeom


def _loss_of_every_op(inputs):
    total = 0
    for case in CASES:
        out = case.fn(*inputs[case.name])
        total = total + (out * out).sum()
    return total


def test_compile_fullgraph_matches_eager(backend):
    inputs = {case.name: sample(case, (5,), torch.float64, seed=3) for case in CASES}
    leaves = [x.requires_grad_(True) for case in CASES for x in inputs[case.name]]
    # the backend fixture has chosen the path
    eager = _loss_of_every_op(inputs)
    eager_grads = torch.autograd.grad(eager, leaves)
    torch._dynamo.reset()
    compiled = torch.compile(_loss_of_every_op, fullgraph=True)(inputs)
    compiled_grads = torch.autograd.grad(compiled, leaves)
    # Eager mode keeps forward mode (the Function with jvp), compiled code the traceable twin.
    omega, v = inputs["rotate_angle_axis"]
    jac = torch.func.jacfwd(torch_imgeom.rotate_angle_axis)(omega[0].detach(), v[0].detach())
    assert jac.shape == (3, 3)
    torch.testing.assert_close(compiled, eager, rtol=1e-12, atol=0)
    for a, b in zip(compiled_grads, eager_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)
