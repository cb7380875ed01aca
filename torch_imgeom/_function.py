"""One factory for the autograd Functions of every op.

Each op supplies three pieces of math: its value, its vector-Jacobian product (reverse
mode) and its Jacobian-vector product (forward mode), all written with the analytic
Jacobians in plain differentiable torch ops. Double backward then differentiates the
analytic VJP itself, and ``generate_vmap_rule`` lets ``torch.func`` batch through it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ._linalg import sum_to

ValueFn = Callable[..., torch.Tensor]
VjpFn = Callable[..., Sequence[torch.Tensor | None]]
JvpFn = Callable[..., torch.Tensor]


def analytic_function(
    name: str, value: ValueFn, vjp: VjpFn, jvp: JvpFn | None
) -> type[torch.autograd.Function]:
    """Make a ``torch.autograd.Function`` from an op's value, VJP and JVP.

    With ``jvp=None`` the Function has no forward-mode rule: Dynamo cannot trace a Function
    with a custom ``jvp``, so ``torch.compile`` gets this variant (see ``_dispatch``).

    Args:
        name: class name, shown in ``grad_fn``.
        value: ``value(*inputs) -> output``.
        vjp: ``vjp(grad_output, needs, *inputs) -> grads``: one gradient per input at the
            broadcast batch shape (``None`` where ``needs[i]`` is false).
        jvp: ``jvp(tangents, *inputs) -> tangent_output``: tangents hold ``None`` for
            inputs without one; or None.
    """

    def forward(*inputs: torch.Tensor) -> torch.Tensor:
        return value(*inputs)

    def setup_context(ctx, inputs, output) -> None:  # noqa: ANN001
        ctx.save_for_backward(*inputs)
        if jvp is not None:
            ctx.save_for_forward(*inputs)

    def backward(ctx, grad_output: torch.Tensor):  # noqa: ANN001, ANN202
        inputs = ctx.saved_tensors
        grads = vjp(grad_output, tuple(ctx.needs_input_grad), *inputs)
        return tuple(
            sum_to(g, x) if need else None for g, x, need in zip(grads, inputs, ctx.needs_input_grad, strict=True)
        )

    def forward_ad(ctx, *tangents: torch.Tensor | None) -> torch.Tensor:  # noqa: ANN001
        return jvp(tangents, *ctx.saved_tensors)

    members = {
        "generate_vmap_rule": True,
        "forward": staticmethod(forward),
        "setup_context": staticmethod(setup_context),
        "backward": staticmethod(backward),
    }
    if jvp is not None:
        members["jvp"] = staticmethod(forward_ad)
    return type(name, (torch.autograd.Function,), members)


def contract(jacobian: torch.Tensor, tangent: torch.Tensor, in_dims: int) -> torch.Tensor:
    """J @ vec(tangent): flatten the last ``in_dims`` dims of the tangent row by row."""
    flat = tangent.flatten(-in_dims) if in_dims > 1 else tangent
    return (jacobian @ flat.unsqueeze(-1)).squeeze(-1)


def jvp_from_jacobians(
    jacobians: Sequence[torch.Tensor], tangents: Sequence[torch.Tensor | None], in_dims: Sequence[int]
) -> torch.Tensor:
    """Sum of J_i t_i over the inputs that have a tangent."""
    out = None
    for jac, tan, nd in zip(jacobians, tangents, in_dims, strict=True):
        if tan is None:
            continue
        term = contract(jac, tan, nd)
        out = term if out is None else out + term
    if out is None:
        raise RuntimeError("jvp called without any tangent")
    return out
