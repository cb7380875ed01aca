"""The C++ extension ``torch_imgeom._C``: loading it and teaching PyTorch about its ops.

Every op ``name`` of ``_registry.OPS`` has three dispatcher ops in the ``torch_imgeom``
namespace (declared in ``csrc/imgeom_kernels.cpp``):

- ``name(*inputs) -> value``
- ``name_backward(grad, *inputs) -> grads``: one gradient per input, with its shape;
- ``name_jacobians(*inputs) -> (value, J_1, ..., J_k)`` over the broadcast batch.

Here each gets a fake (meta) kernel for ``torch.compile``, a vmap rule for ``torch.func``
and an autograd formula: ``name`` differentiates through ``name_backward``; ``name_backward``
and ``name_jacobians`` differentiate the torch-path formulas of the same op (the same
math, written in differentiable torch ops), which gives double backward.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

# The topic modules fill OPS; import them here so that registration never depends on the
# order of imports in __init__.py.
from . import affine, homogeneous, norm, projection, rotation, scalar  # noqa: F401
from ._function import analytic_function
from ._linalg import sum_to
from ._registry import OPS, Op

LOAD_ERROR: str | None = None
try:
    from . import _C  # noqa: F401  (loading it registers the ops with the dispatcher)
except ImportError as error:  # not built, or built against another torch
    LOAD_ERROR = f"{type(error).__name__}: {error}"

LOADED = LOAD_ERROR is None

# --- output shapes, for the fake kernels ---------------------------------------------------

Shapes = Callable[..., list[tuple[int, ...]]]

# Per op: the trailing shapes of (value, J_1, ..., J_k) given the inputs.
_TAILS: dict[str, Shapes] = {
    "sinc": lambda x: [(), ()],
    "parameterize_homogeneous": lambda v: [(v.shape[-1] - 1,), (v.shape[-1] - 1, v.shape[-1])],
    "deparameterize_homogeneous": lambda v: [(v.shape[-1] + 1,), (v.shape[-1] + 1, v.shape[-1])],
    "normalize_homogeneous_parameter": lambda v: [(v.shape[-1],), (v.shape[-1], v.shape[-1])],
    "vector_norm": lambda v: [(), (1, v.shape[-1])],
    "project_points": lambda P, X: [(2,), (2, 12), (2, 4)],
    "apply_homography": lambda H, x: [(2,), (2, 9), (2, 3)],
    "affine_transform": lambda A, t, v: [
        (A.shape[-2],),
        (A.shape[-2], A.shape[-2] * A.shape[-1]),
        (A.shape[-2], A.shape[-2]),
        (A.shape[-2], A.shape[-1]),
    ],
    "rotate_angle_axis": lambda omega, v: [(3,), (3, 3), (3, 3)],
    "angle_axis_to_rotation_matrix": lambda omega: [(3, 3), (9, 3)],
    "project_points_normalized": lambda omega, t, X: [(2,), (2, 3), (2, 3), (2, 3)],
}


def _tail_dims(op: Op) -> list[int]:
    return [len(tail) for _, tail in op.args]


def _batch_shape(op: Op, inputs: Sequence[torch.Tensor]) -> torch.Size:
    dims = _tail_dims(op)
    return torch.broadcast_shapes(*(x.shape[: x.dim() - d] for x, d in zip(inputs, dims, strict=True)))


def _new(like: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    return like.new_empty(tuple(shape))  # contiguous, as the kernels return


def _fake_value(op: Op) -> Callable[..., torch.Tensor]:
    def fake(*inputs: torch.Tensor) -> torch.Tensor:
        return _new(inputs[-1], (*_batch_shape(op, inputs), *_TAILS[op.name](*inputs)[0]))

    return fake


def _fake_backward(op: Op) -> Callable[..., torch.Tensor | tuple[torch.Tensor, ...]]:
    def fake(grad: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        grads = tuple(_new(x, x.shape) for x in inputs)
        return grads[0] if len(grads) == 1 else grads

    return fake


def _fake_jacobians(op: Op) -> Callable[..., tuple[torch.Tensor, ...]]:
    def fake(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        batch = _batch_shape(op, inputs)
        return tuple(_new(inputs[-1], (*batch, *tail)) for tail in _TAILS[op.name](*inputs))

    return fake


# --- the torch-path formulas, for the autograd of backward and Jacobian ops -----------------


def torch_path_vjp(op: Op, grad: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The torch-path VJP of ``op``, each gradient reduced to its input's shape."""
    grads = op.vjp(grad, (True,) * len(inputs), *inputs)
    return tuple(sum_to(g, x) for g, x in zip(grads, inputs, strict=True))


def torch_path_jacobians(op: Op, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The torch-path ``(value, J_1, ..., J_k)``, expanded over the broadcast batch as the kernels return."""
    value, *jacs = op.jacobians(*inputs)
    if op.elementwise:
        return (value, *jacs)
    batch = _batch_shape(op, inputs)
    value = value.expand((*batch, *value.shape[value.dim() - op.value_dims :]))
    return (value, *(j.expand(*batch, *j.shape[-2:]) for j in jacs))


def _differentiate(fn: Callable[..., tuple[torch.Tensor, ...]], n_outputs: int) -> tuple[Callable, Callable]:
    """(setup_context, backward) that differentiate ``fn`` (the torch-path twin of a kernel)."""

    def setup_context(ctx, inputs, output) -> None:  # noqa: ANN001
        ctx.save_for_backward(*inputs)

    def backward(ctx, *cotangents: torch.Tensor | None) -> tuple[torch.Tensor | None, ...]:  # noqa: ANN001
        inputs = ctx.saved_tensors
        outputs, pullback = torch.func.vjp(fn, *inputs)
        filled = tuple(torch.zeros_like(o) if c is None else c for o, c in zip(outputs, cotangents, strict=True))
        grads = pullback(filled)
        return tuple(g if need else None for g, need in zip(grads, ctx.needs_input_grad, strict=True))

    return setup_context, backward


def _as_tuple(x: torch.Tensor | Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    return (x,) if isinstance(x, torch.Tensor) else tuple(x)


def _register_autograd(op: Op) -> None:
    ops = torch.ops.torch_imgeom
    backward_op = getattr(ops, f"{op.name}_backward")

    def setup_value(ctx, inputs, output) -> None:  # noqa: ANN001
        ctx.save_for_backward(*inputs)

    def backward_value(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # noqa: ANN001
        grads = _as_tuple(backward_op(grad, *ctx.saved_tensors))
        return tuple(g if need else None for g, need in zip(grads, ctx.needs_input_grad, strict=True))

    torch.library.register_autograd(f"torch_imgeom::{op.name}", backward_value, setup_context=setup_value)

    def vjp_twin(grad: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torch_path_vjp(op, grad, *inputs)

    setup, backward = _differentiate(vjp_twin, len(op.args))
    torch.library.register_autograd(f"torch_imgeom::{op.name}_backward", backward, setup_context=setup)

    def jacobians_twin(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torch_path_jacobians(op, *inputs)

    setup, backward = _differentiate(jacobians_twin, len(op.args) + 1)
    torch.library.register_autograd(f"torch_imgeom::{op.name}_jacobians", backward, setup_context=setup)


# --- vmap rules ------------------------------------------------------------------------------


def _vmap_rule(kernel: Callable, tail_dims: Sequence[int], backward: bool) -> Callable:
    """Fold the vmapped dim into the leading batch dim the kernels broadcast over.

    Each vmapped input gets its vmapped dim first and is padded with size-1 dims up to the
    largest batch rank, so it broadcasts as ``(B, *batch)``. A backward kernel returns one
    gradient per input with the input's shape, so there every input must carry ``B``.
    """

    def rule(info, in_dims: Sequence[int | None], *args: torch.Tensor) -> tuple:  # noqa: ANN001
        size = info.batch_size
        ranks = [x.dim() - (d is not None) - t for x, d, t in zip(args, in_dims, tail_dims, strict=True)]
        top = max(ranks)
        moved = []
        for x, d, rank in zip(args, in_dims, ranks, strict=True):
            if d is None:
                if backward:
                    padded = x.reshape((1,) * (top - rank + 1) + tuple(x.shape))
                    x = padded.expand(size, *((-1,) * (padded.dim() - 1)))
                moved.append(x)
            else:
                x = x.movedim(d, 0)
                moved.append(x.reshape((size,) + (1,) * (top - rank) + tuple(x.shape[1:])))
        out = kernel(*moved)
        if not backward:
            if isinstance(out, torch.Tensor):
                return out, 0
            return tuple(out), (0,) * len(out)
        # Gradients of the inputs (args[1:], after grad): back to (B, *per-sample shape).
        grads = []
        for g, x, d in zip(_as_tuple(out), args[1:], in_dims[1:], strict=True):
            per_sample = tuple(x.shape) if d is None else tuple(s for k, s in enumerate(x.shape) if k != d)
            grads.append(g.reshape(size, *per_sample))
        if isinstance(out, torch.Tensor):
            return grads[0], 0
        return tuple(grads), (0,) * len(grads)

    return rule


def _register_vmap(op: Op) -> None:
    ops = torch.ops.torch_imgeom
    tails = _tail_dims(op)
    value_dims = op.value_dims if not op.elementwise else 0
    torch.library.register_vmap(f"torch_imgeom::{op.name}", _vmap_rule(getattr(ops, op.name), tails, False))
    torch.library.register_vmap(
        f"torch_imgeom::{op.name}_jacobians", _vmap_rule(getattr(ops, f"{op.name}_jacobians"), tails, False)
    )
    torch.library.register_vmap(
        f"torch_imgeom::{op.name}_backward",
        _vmap_rule(getattr(ops, f"{op.name}_backward"), [value_dims, *tails], True),
    )


# --- eager entry points ------------------------------------------------------------------------

#: Per op, an autograd.Function over the kernels for eager calls: its backward is the C++
#: backward kernel, its forward-mode (jvp) the torch-path formula, so forward AD and
#: ``torch.func.jvp`` work on this path too. Under ``torch.compile`` the ops are called
#: directly instead (Dynamo traces them through the dispatcher; it cannot trace a custom jvp).
FUNCTIONS: dict[str, type[torch.autograd.Function]] = {}


def _eager_function(op: Op) -> type[torch.autograd.Function]:
    kernel = getattr(torch.ops.torch_imgeom, op.name)
    backward_op = getattr(torch.ops.torch_imgeom, f"{op.name}_backward")

    def vjp(grad: torch.Tensor, needs: tuple[bool, ...], *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return _as_tuple(backward_op(grad, *inputs))

    class_name = "".join(part.title() for part in op.name.split("_")) + "CppFunction"
    return analytic_function(class_name, kernel, vjp, op.jvp)


def apply(name: str, *inputs: torch.Tensor) -> torch.Tensor:
    """Evaluate op ``name`` on the C++ kernels (inputs already validated)."""
    if torch.compiler.is_compiling():
        return getattr(torch.ops.torch_imgeom, name)(*inputs)
    return FUNCTIONS[name].apply(*inputs)


def jacobians(name: str, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``(value, J_1, ..., J_k)`` from the C++ Jacobian kernel."""
    return tuple(getattr(torch.ops.torch_imgeom, f"{name}_jacobians")(*inputs))


def _register_all() -> None:
    missing = set(_TAILS) - set(OPS)
    if missing:
        raise RuntimeError(f"torch_imgeom._cpp imported before the ops {sorted(missing)} were registered")
    for name in _TAILS:
        op = OPS[name]
        torch.library.register_fake(f"torch_imgeom::{op.name}", _fake_value(op))
        torch.library.register_fake(f"torch_imgeom::{op.name}_backward", _fake_backward(op))
        torch.library.register_fake(f"torch_imgeom::{op.name}_jacobians", _fake_jacobians(op))
        _register_autograd(op)
        _register_vmap(op)
        FUNCTIONS[op.name] = _eager_function(op)


if LOADED:
    _register_all()
