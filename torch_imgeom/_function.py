"""The autograd Functions of every op, and what makes them compose with ``torch.func``.

Each op supplies its value, its vector-Jacobian product (reverse mode) and its
Jacobian-vector product (forward mode), written with the analytic Jacobians in plain
differentiable torch ops. From those, ``autograd_function`` builds one
``torch.autograd.Function`` with

- ``backward``: the analytic VJP; double backward differentiates the VJP itself;
- ``jvp``: the analytic JVP, run by ``functorch_jvp`` (below) so that it composes with an
  outer forward-mode level (``jacfwd(jacfwd(f))``);
- ``vmap``: the op batches natively (it broadcasts over leading dims), so a vmapped call
  folds the vmapped dim into the batch and applies the Function again one level down.

Why ``functorch_jvp``: PyTorch runs a custom ``jvp`` with forward-mode AD switched off, for
every level at once, so a forward-mode level *outside* the one being computed loses the
derivative of the tangent and ``jacfwd(jacfwd(f))`` comes out zero (pytorch/pytorch#197867,
open in 2.13). ``functorch_jvp`` does for the jvp what functorch's own machinery does for
the forward: unwrap the tensors of the current level, switch forward mode back on, run the
formula one level down, and wrap its result for the current level. The generated vmap rule
(``generate_vmap_rule``) would put a vmap level between the jvp and its Jvp level, which
``functorch_jvp`` cannot see through; hence the explicit ``vmap`` rule.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch._C._functorch import (
    TransformType,
    _unwrap_for_grad,
    _wrap_for_grad,
    is_legacy_batchedtensor,
    peek_interpreter_stack,
)
from torch._functorch.pyfunctorch import retrieve_all_functorch_interpreters, retrieve_current_functorch_interpreter
from torch._subclasses.fake_tensor import is_fake
from torch.autograd import forward_ad

from ._linalg import sum_to

ValueFn = Callable[..., torch.Tensor]
#: ``vjp(grad_output, needs, *inputs) -> grads``: one gradient per input at the broadcast
#: batch shape (None where ``needs[i]`` is false); ``sum_to`` reduces it.
VjpFn = Callable[..., Sequence[torch.Tensor | None]]
#: ``jvp(tangents, *inputs) -> tangent_output``; tangents hold None for inputs without one.
JvpFn = Callable[..., torch.Tensor]


def in_functorch_transform() -> bool:
    """Whether a ``torch.func`` transform (grad, jvp, vmap, ...) is active."""
    return peek_interpreter_stack() is not None


def only_vmap_levels(allow_none: bool = False) -> bool:
    """Whether there are active ``torch.func`` transforms (or, with ``allow_none``, none) and all
    of them are ``vmap``s: no transform differentiates a result computed there."""
    stack = retrieve_all_functorch_interpreters()
    return (allow_none or bool(stack)) and all(i.key() == TransformType.Vmap for i in stack)


def traced(x: torch.Tensor) -> bool:
    """Whether a computation on ``x`` is being traced (torch.compile, a torch.func transform, or
    fake tensors, as ``torch.library.opcheck``'s AOT dispatch traces them): no data-dependent
    Python control flow there."""
    return torch.compiler.is_compiling() or in_functorch_transform() or is_fake(x)


def functorch_jvp(
    jvp: JvpFn,
    tangents: Sequence[torch.Tensor | None],
    saved: Sequence[torch.Tensor],
    kernel_jvp: JvpFn | None = None,
) -> torch.Tensor:
    """``jvp(tangents, *saved)``, differentiable by the forward-mode levels below the current one.

    Below a ``torch.func.jvp`` level with only vmaps under it (``jacfwd`` over vmapped samples),
    and for core dual numbers outside any transform, ``kernel_jvp`` instead: the C++ path's
    explicit-Jacobian kernel contracted with the tangents. Nothing differentiates the tangent
    there in forward mode; its core forward-AD level is the transform's own (core forward AD has
    one level, so no user's dual numbers live beside it)."""
    if not in_functorch_transform():
        # core forward AD (forward_ad.dual_level) has one level, and a custom jvp runs with it
        # switched off: nothing differentiates the tangent in forward mode, so the kernel may
        # compute it (a graph at the base differentiates the kernel by its registered twin).
        # Not for the legacy vmap's batched tangents (gradcheck's batched forward grad), which
        # the kernels have no batching rule for.
        legacy = any(t is not None and is_legacy_batchedtensor(t) for t in (*tangents, *saved))
        return (jvp if kernel_jvp is None or legacy else kernel_jvp)(tuple(tangents), *saved)
    interpreter = retrieve_current_functorch_interpreter()
    if interpreter.key() != TransformType.Jvp:
        # Core forward AD underneath a functorch transform: the tangent is of the lowest level.
        return jvp(tuple(tangents), *saved)
    level = interpreter.level()

    def unwrap(x: torch.Tensor | None) -> torch.Tensor | None:
        return None if x is None else _unwrap_for_grad(x, level)

    with forward_ad._set_fwd_grad_enabled(True), interpreter.lower():
        lowered_tangents = tuple(unwrap(t) for t in tangents)
        lowered = tuple(unwrap(x) for x in saved)
        # the stack with this level lowered: vmaps or nothing, so nothing differentiates the tangent
        fast = kernel_jvp is not None and only_vmap_levels(allow_none=True)
        out = (kernel_jvp if fast else jvp)(lowered_tangents, *lowered)  # type: ignore[misc]
    return _wrap_for_grad(out, level)


def fold_vmap(apply: Callable[..., torch.Tensor], tail_dims: Sequence[int]) -> Callable[..., Any]:
    """A ``vmap`` staticmethod for an op that broadcasts over its leading (batch) dims.

    Each vmapped input gets its vmapped dim first and is padded with size-1 dims up to the
    largest batch rank, so that it broadcasts as ``(B, *batch)``; the output's dim 0 is B.
    """

    def vmap(info: Any, in_dims: Sequence[int | None], *inputs: torch.Tensor) -> tuple[torch.Tensor, int]:
        size = info.batch_size
        ranks = [x.dim() - (d is not None) - t for x, d, t in zip(inputs, in_dims, tail_dims, strict=True)]
        top = max(ranks)
        moved = []
        for x, d, rank in zip(inputs, in_dims, ranks, strict=True):
            if d is None:
                moved.append(x)
                continue
            x = x.movedim(d, 0)
            moved.append(x.reshape((size,) + (1,) * (top - rank) + tuple(x.shape[1:])))
        return apply(*moved), 0

    return vmap


def autograd_function(
    name: str,
    value: ValueFn,
    vjp: VjpFn,
    jvp: JvpFn | None,
    tail_dims: Sequence[int],
) -> type[torch.autograd.Function]:
    """The ``torch.autograd.Function`` of an op on the torch path.

    With ``jvp=None`` it has no forward mode and no vmap rule: that variant is for
    ``torch.compile``, whose Dynamo cannot trace a custom ``jvp``.

    Args:
        name: class name, shown in ``grad_fn``.
        value: ``value(*inputs) -> output``.
        vjp: the analytic VJP (see ``VjpFn``).
        jvp: the analytic JVP (see ``JvpFn``), or None.
        tail_dims: the number of trailing (non-batch) dims of each input.
    """

    def forward(*inputs: torch.Tensor) -> torch.Tensor:
        return value(*inputs)

    def setup_context(ctx: Any, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:  # noqa: ARG001 (called by keyword)
        ctx.save_for_backward(*inputs)
        if jvp is not None:
            ctx.save_for_forward(*inputs)

    def backward(ctx: Any, grad_output: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        inputs = ctx.saved_tensors
        needs = tuple(ctx.needs_input_grad)
        grads = vjp(grad_output, needs, *inputs)
        return tuple(sum_to(g, x) if need else None for g, x, need in zip(grads, inputs, needs, strict=True))

    members: dict[str, Any] = {
        "forward": staticmethod(forward),
        "setup_context": staticmethod(setup_context),
        "backward": staticmethod(backward),
    }
    if jvp is not None:

        def forward_ad(ctx: Any, *tangents: torch.Tensor | None) -> torch.Tensor:
            return functorch_jvp(jvp, tangents, ctx.saved_tensors)

        members["jvp"] = staticmethod(forward_ad)
    cls = type(name, (torch.autograd.Function,), members)
    if jvp is not None:
        cls.vmap = staticmethod(fold_vmap(cls.apply, tail_dims))  # type: ignore[attr-defined]
    return cls


# --- helpers for writing an op's JVP from its Jacobians ------------------------------------


def contract(jacobian: torch.Tensor, tangent: torch.Tensor, in_dims: int) -> torch.Tensor:
    """J @ vec(tangent): flatten the last ``in_dims`` dims of the tangent row by row."""
    flat = tangent.flatten(-in_dims) if in_dims > 1 else tangent
    columns = jacobian.shape[-1]
    if columns > 4:
        return (jacobian @ flat.unsqueeze(-1)).squeeze(-1)
    # a few columns: their weighted sum, 2x faster than a batched matmul of tiny matrices
    # (10,000 3x3 times 6 tangents: 1.3 ms against 2.6, under vmap 1.5 against 3.5)
    out = jacobian[..., 0] * flat[..., 0:1]
    for k in range(1, columns):
        out = out + jacobian[..., k] * flat[..., k : k + 1]
    return out


class BatchedContract(torch.autograd.Function):
    """``J @ t`` for J ``(*, R, C)`` and t ``(*, C)``, whose vmap rule keeps J unexpanded: where
    only the tangent is vmapped (``jacfwd``'s basis beside the Jacobian of the samples), the vmapped
    dim becomes the columns of one batched matmul, ``(*, R, C) @ (*, C, B)``. The generic rule
    expands J over the basis and multiplies B x N matrices of one column: for project_points (2 x
    12 over 16 basis tangents, N = 1e4) the contraction alone took 19 against 4 ms, and its
    ``vmap(jacfwd)`` 17.4 against 15.3 ms (jacfwd's own basis is most of the rest). For the C++
    path's kernel JVP, which runs under vmaps only (no forward-mode rule here); differentiable at
    the base."""

    @staticmethod
    def forward(jacobian: torch.Tensor, tangent: torch.Tensor) -> torch.Tensor:
        return (jacobian @ tangent.unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[torch.Tensor, torch.Tensor], output: torch.Tensor) -> None:  # noqa: ARG004
        ctx.save_for_backward(*inputs)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        jacobian, tangent = ctx.saved_tensors
        need_j, need_t = ctx.needs_input_grad
        dj = sum_to(grad.unsqueeze(-1) * tangent.unsqueeze(-2), jacobian) if need_j else None
        dt = sum_to((jacobian.mT @ grad.unsqueeze(-1)).squeeze(-1), tangent) if need_t else None
        return dj, dt

    @staticmethod
    def vmap(info: Any, in_dims: tuple[int | None, int | None], jacobian: torch.Tensor, tangent: torch.Tensor) -> Any:
        j_dim, t_dim = in_dims
        if j_dim is None and t_dim is not None:
            out = jacobian @ tangent.movedim(t_dim, -1)  # (*, R, B)
            return out, out.dim() - 1
        return _fold_contract(info, in_dims, jacobian, tangent)  # J vmapped: into the batch


#: BatchedContract's rule where J is vmapped: the vmapped dim folded into the broadcast batch.
_fold_contract = fold_vmap(lambda jacobian, tangent: BatchedContract.apply(jacobian, tangent), (2, 1))


def contract_batched(jacobian: torch.Tensor, tangent: torch.Tensor, in_dims: int) -> torch.Tensor:
    """``contract`` for the C++ path's kernel JVP (under vmaps only): ``BatchedContract`` above 4
    columns."""
    if jacobian.shape[-1] <= 4:
        return contract(jacobian, tangent, in_dims)
    return BatchedContract.apply(jacobian, tangent.flatten(-in_dims) if in_dims > 1 else tangent)


def jvp_from_jacobians(
    jacobians: Sequence[torch.Tensor],
    tangents: Sequence[torch.Tensor | None],
    in_dims: Sequence[int],
    contract: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor] = contract,
) -> torch.Tensor:
    """Sum of J_i t_i over the inputs that have a tangent (``contract`` multiplies one)."""
    out = None
    for jac, tan, nd in zip(jacobians, tangents, in_dims, strict=True):
        if tan is None:
            continue
        term = contract(jac, tan, nd)
        out = term if out is None else out + term
    if out is None:
        raise RuntimeError("jvp called without any tangent")
    return out
