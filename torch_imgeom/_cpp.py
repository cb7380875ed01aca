"""The C++ kernels of an op: teaching PyTorch about them, and the Function that runs them.

Every op with a kernel has four dispatcher ops in the ``torch_imgeom`` namespace, declared
and implemented in ``csrc/`` (``IMGEOM_OPS`` in ``imgeom_kernels.cpp``):

- ``name(*inputs) -> value``;
- ``name_backward(grad, *inputs) -> grads``: one gradient per input, with its shape;
- ``name_jacobians(*inputs) -> (value, J_1, ..., J_k)`` over the broadcast batch;
- ``name_jacobians_out(*inputs, *, value, J_1, ..., J_k)``: the same, written into given tensors.

``register`` gives each a fake (meta) kernel for ``torch.compile``, a vmap rule and an
autograd formula (used by ``torch.compile`` and by direct calls of the raw ops): the value
differentiates through ``name_backward``; ``name_backward`` and ``name_jacobians``
differentiate the torch-path formulas of the same op, which gives double backward.

``cpp_function`` is the Function eager calls use. The kernels compute values, first
derivatives and Jacobians of plain tensors; every derivative of those (double backward,
``torch.func`` transforms, forward mode) is taken of the torch-path twin of the same
formula, so that nothing a kernel computes ever has to be differentiated by autograd.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch._C._functorch import TransformType
from torch._functorch.pyfunctorch import retrieve_all_functorch_interpreters

from ._backend import LOADED
from ._function import fold_vmap, functorch_jvp, in_functorch_transform, only_vmap_levels
from ._linalg import sum_to

if TYPE_CHECKING:
    from ._op import Op


def raw(name: str) -> Any:
    """``torch.ops.torch_imgeom.<name>``."""
    return getattr(torch.ops.torch_imgeom, name)


@functools.cache
def undifferentiated(name: str) -> Callable[..., Any]:
    """``torch.ops.torch_imgeom.<name>`` dispatched below autograd, for a call with nothing to
    differentiate (``needs_torch_formula`` false, not compiling): its autograd kernel is the
    Python one ``register_autograd`` installs, about 10 us a call even under no_grad (rotate at 19
    points: 21 -> 11 us), and it would only pass the call on. Its results have no graph."""
    op = getattr(torch.ops.torch_imgeom, name).default
    below = torch._C._AutoDispatchBelowAutograd

    def call(*args: Any, **kwargs: Any) -> Any:
        with below():
            return op(*args, **kwargs)

    return call


def _as_tuple(x: torch.Tensor | Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    return (x,) if isinstance(x, torch.Tensor) else tuple(x)


def needs_torch_formula(tensors: Sequence[torch.Tensor]) -> bool:
    """Whether a result must stay differentiable: a transform, a graph or a dual number is live."""
    if in_functorch_transform():
        return True
    if torch.is_grad_enabled() and any(x.requires_grad for x in tensors):
        return True
    if torch.autograd.forward_ad._current_level >= 0:
        return any(torch.autograd.forward_ad.unpack_dual(x).tangent is not None for x in tensors)
    return False


def kernel_under_vmap() -> bool:
    """Whether the kernels may run under the active transforms: vmaps only (``jacrev``'s basis
    over vmapped samples) and no core dual numbers. No transform differentiates the result: the
    kernels' vmap rules run them once over the folded batch, and their registered autograd
    formulas (torch twins) differentiate them for a graph at the base."""
    return only_vmap_levels() and torch.autograd.forward_ad._current_level < 0


def backward_under_one_grad_level() -> bool:
    """Whether a backward runs for ``torch.func.grad`` (its level the innermost, no other
    reverse or forward level, vmaps outside it, no core dual numbers): there the backward kernel
    runs, through ``backward_kernel_function``. ``grad`` takes its gradient with create_graph,
    but nothing differentiates that at its own level unless the function itself calls autograd
    with create_graph, which the Function's twin then serves. Under more reverse levels (``grad``
    of ``grad``), a forward level, or create_graph at the base, a second derivative is what the
    call is for: the torch formula records it at once, where the twin would recompute it."""
    if torch.autograd.forward_ad._current_level >= 0:
        return False
    stack = retrieve_all_functorch_interpreters()
    if not stack or stack[-1].key() != TransformType.Grad:
        return False
    return all(i.key() == TransformType.Vmap for i in stack[:-1])


def backward_kernel_function(op: Op, backward_kernel: Callable[..., Any]) -> type[torch.autograd.Function]:
    """``(grad, *inputs) -> grads`` by the backward kernel, differentiable under reverse-mode
    ``torch.func`` levels and vmaps: functorch runs its forward a level down (at the bottom, the
    kernel's vmap rule folds every vmap into one call), and its backward differentiates the
    torch twin of the same VJP. The registered autograd of the raw op serves a graph at the base
    only: functorch refuses Functions without ``setup_context``, as ``torch.library``'s are."""

    def contiguous_kernel(grad: torch.Tensor, *inputs: torch.Tensor) -> Any:
        return backward_kernel(grad.contiguous(), *inputs)

    def forward(grad: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return _as_tuple(contiguous_kernel(grad, *inputs))

    kernel_rule = _vmap_rule(contiguous_kernel, [len(op.out_tail_symbols), *op.tail_dims], True)

    def vmap(info: Any, in_dims: Sequence[int | None], *args: torch.Tensor) -> tuple:
        # the raw op's own rule: one kernel call over the folded batch (a tuple, as forward's)
        out, dims = kernel_rule(info, in_dims, *args)
        return ((out,), (dims,)) if isinstance(out, torch.Tensor) else (out, dims)

    setup_context, backward = _differentiate(vjp_twin_of(op))
    class_name = "".join(part.title() for part in op.name.split("_")) + "CppBackward"
    return type(
        class_name,
        (torch.autograd.Function,),
        {
            "forward": staticmethod(forward),
            "setup_context": staticmethod(setup_context),
            "backward": staticmethod(backward),
            "vmap": staticmethod(vmap),
        },
    )


def cpp_function(op: Op) -> type[torch.autograd.Function]:
    """The Function of eager calls on the C++ path: forward and first backward in C++."""
    kernel = raw(op.name)
    backward_kernel = raw(f"{op.name}_backward")

    def forward(*inputs: torch.Tensor) -> torch.Tensor:
        return kernel(*inputs)

    def setup_context(ctx: Any, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:  # noqa: ARG001 (called by keyword)
        ctx.save_for_backward(*inputs)
        ctx.save_for_forward(*inputs)

    differentiable_backward = backward_kernel_function(op, backward_kernel)

    def backward(ctx: Any, grad_output: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        inputs = ctx.saved_tensors
        needs = tuple(ctx.needs_input_grad)
        if not needs_torch_formula((grad_output, *inputs)) or kernel_under_vmap():
            grads = _as_tuple(backward_kernel(grad_output.contiguous(), *inputs))
        elif backward_under_one_grad_level():  # the kernel, differentiable by its twin
            grads = differentiable_backward.apply(grad_output, *inputs)
        else:  # a second derivative to come: the differentiable torch formula
            formula = op.vjp(grad_output, needs, *inputs)
            return tuple(sum_to(g, x) if n else None for g, x, n in zip(formula, inputs, needs, strict=True))
        return tuple(g if n else None for g, n in zip(grads, needs, strict=True))

    jacobians_kernel = raw(f"{op.name}_jacobians")

    def kernel_jvp(tangents: Sequence[torch.Tensor | None], *inputs: torch.Tensor) -> torch.Tensor:
        return op.jvp_of(_as_tuple(jacobians_kernel(*inputs))[1:], tangents, inputs, under_vmaps_only=True)

    def forward_ad(ctx: Any, *tangents: torch.Tensor | None) -> torch.Tensor:
        return functorch_jvp(op.jvp_fn, tangents, ctx.saved_tensors, kernel_jvp)

    class_name = "".join(part.title() for part in op.name.split("_")) + "CppFunction"
    cls = type(
        class_name,
        (torch.autograd.Function,),
        {
            "forward": staticmethod(forward),
            "setup_context": staticmethod(setup_context),
            "backward": staticmethod(backward),
            "jvp": staticmethod(forward_ad),
        },
    )
    cls.vmap = staticmethod(fold_vmap(cls.apply, op.tail_dims))  # type: ignore[attr-defined]
    return cls


# --- registration with torch.library -------------------------------------------------------


def _fake_value(op: Op) -> Callable[..., torch.Tensor]:
    def fake(*inputs: torch.Tensor) -> torch.Tensor:
        batch, sizes = op.validate(inputs)
        return inputs[-1].new_empty((*batch, *op.out_tail(sizes)))

    return fake


def _fake_backward(op: Op) -> Callable[..., torch.Tensor | tuple[torch.Tensor, ...]]:
    def fake(grad: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:  # noqa: ARG001
        op.validate(inputs)
        grads = tuple(x.new_empty(x.shape) for x in inputs)
        return grads[0] if len(grads) == 1 else grads

    return fake


def _fake_jacobians(op: Op) -> Callable[..., tuple[torch.Tensor, ...]]:
    def fake(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        batch, sizes = op.validate(inputs)
        return tuple(inputs[-1].new_empty((*batch, *tail)) for tail in op.result_tails(sizes))

    return fake


def _fake_jacobians_out(op: Op) -> Callable[..., None]:
    def fake(*inputs: torch.Tensor, **out: torch.Tensor) -> None:
        batch, sizes = op.validate(inputs)
        for name, tail in zip(op.result_names, op.result_tails(sizes), strict=True):
            shape = (*batch, *tail)
            if tuple(out[name].shape) != shape:
                raise ValueError(f"{op.name}: out {name!r} must have shape {shape}, got {tuple(out[name].shape)}")

    return fake


def vjp_twin_of(op: Op) -> Callable[..., tuple[torch.Tensor, ...]]:
    """``(grad, *inputs) -> grads`` in torch ops: what the backward kernel computes, each
    gradient with its input's shape."""

    def vjp_twin(grad: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        grads = op.vjp(grad, (True,) * len(inputs), *inputs)
        return tuple(sum_to(g, x) for g, x in zip(grads, inputs, strict=True))  # type: ignore[misc]

    return vjp_twin


def _differentiate(fn: Callable[..., tuple[torch.Tensor, ...]]) -> tuple[Callable, Callable]:
    """(setup_context, backward) that differentiate ``fn``, the torch-path twin of a kernel."""

    def setup_context(ctx: Any, inputs: tuple[torch.Tensor, ...], output: Any) -> None:  # noqa: ARG001 (called by keyword)
        ctx.save_for_backward(*inputs)

    def backward(ctx: Any, *cotangents: torch.Tensor | None) -> tuple[torch.Tensor | None, ...]:
        inputs = ctx.saved_tensors
        outputs, pullback = torch.func.vjp(fn, *inputs)[:2]
        filled = tuple(torch.zeros_like(o) if c is None else c for o, c in zip(outputs, cotangents, strict=True))
        grads = pullback(filled)
        return tuple(g if need else None for g, need in zip(grads, ctx.needs_input_grad, strict=True))

    return setup_context, backward


def register(op: Op) -> None:
    """Fake kernels, autograd formulas and vmap rules of ``op``'s four dispatcher ops."""
    qualified = f"torch_imgeom::{op.name}"
    torch.library.register_fake(qualified, _fake_value(op))
    torch.library.register_fake(f"{qualified}_backward", _fake_backward(op))
    torch.library.register_fake(f"{qualified}_jacobians", _fake_jacobians(op))
    torch.library.register_fake(f"{qualified}_jacobians_out", _fake_jacobians_out(op))

    backward_op = raw(f"{op.name}_backward")

    def setup_value(ctx: Any, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:  # noqa: ARG001 (called by keyword)
        ctx.save_for_backward(*inputs)

    def backward_value(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        grads = _as_tuple(backward_op(grad.contiguous(), *ctx.saved_tensors))
        return tuple(g if need else None for g, need in zip(grads, ctx.needs_input_grad, strict=True))

    torch.library.register_autograd(qualified, backward_value, setup_context=setup_value)

    setup, backward = _differentiate(vjp_twin_of(op))
    torch.library.register_autograd(f"{qualified}_backward", backward, setup_context=setup)
    setup, backward = _differentiate(op.torch_jacobians)
    torch.library.register_autograd(f"{qualified}_jacobians", backward, setup_context=setup)

    tails = op.tail_dims
    value_dims = len(op.out_tail_symbols)
    torch.library.register_vmap(qualified, _vmap_rule(raw(op.name), tails, backward=False))
    torch.library.register_vmap(f"{qualified}_jacobians", _vmap_rule(raw(f"{op.name}_jacobians"), tails, False))
    torch.library.register_vmap(f"{qualified}_backward", _vmap_rule(backward_op, [value_dims, *tails], True))


def _vmap_rule(kernel: Callable, tail_dims: Sequence[int], backward: bool) -> Callable:
    """Fold the vmapped dim into the leading batch dim the kernels broadcast over.

    A backward kernel returns one gradient per input with the input's shape, so there every
    input must carry the vmapped dim.
    """

    def rule(info: Any, in_dims: Sequence[int | None], *args: torch.Tensor) -> tuple:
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
        grads = []
        for g, x, d in zip(_as_tuple(out), args[1:], in_dims[1:], strict=True):
            per_sample = tuple(x.shape) if d is None else tuple(s for k, s in enumerate(x.shape) if k != d)
            grads.append(g.reshape(size, *per_sample))
        if isinstance(out, torch.Tensor):
            return grads[0], 0
        return tuple(grads), (0,) * len(grads)

    return rule


def register_bundle_adjustment_fakes() -> None:
    """Fake kernels of the ``ba_*`` ops (their output shapes), so that ``torch.compile`` and
    ``torch.library.opcheck`` cover them as they cover the geometry ops."""

    def eliminate(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_damping, point_damping, num_cameras, dense):  # noqa: ANN001, ANN202, ARG001
        nc, Nf = Jc.shape[2], point_offsets.shape[0] - 1
        n = num_cameras * nc
        S = Jc.new_empty(n, n) if dense else Jc.new_empty(0, 0)
        return (
            S,
            Jc.new_empty(n),
            Jc.new_empty(num_cameras, nc, nc),
            Jc.new_empty(num_cameras, nc, nc),
            Jc.new_empty(Nf, 3, 3),
            Jc.new_empty(Nf, 3),
        )

    def eliminate_pairs(Jc: torch.Tensor, *args: Any) -> tuple[torch.Tensor, ...]:
        # args: J_point, residuals, obs_camera, point_order, point_offsets, camera_damping,
        # point_damping, num_cameras, pair_offsets, pair_columns
        point_offsets, num_cameras, pair_columns = args[4], args[7], args[9]
        nc, Nf = Jc.shape[2], point_offsets.shape[0] - 1
        return (
            Jc.new_empty(pair_columns.shape[0], nc, nc),
            Jc.new_empty(num_cameras * nc),
            Jc.new_empty(num_cameras, nc, nc),
            Jc.new_empty(num_cameras, nc, nc),
            Jc.new_empty(Nf, 3, 3),
            Jc.new_empty(Nf, 3),
        )

    def back_substitute(Jc, Jp, r, obs_camera, point_order, point_offsets, point_inverse, etr, y_cameras):  # noqa: ANN001, ANN202, ARG001
        return Jc.new_empty(point_offsets.shape[0] - 1, 3), torch.empty((), dtype=torch.float64, device=Jc.device)

    def schur_matvec(Jc, Jp, obs_camera, point_order, point_offsets, point_inverse, ftf, x):  # noqa: ANN001, ANN202, ARG001
        return Jc.new_empty(ftf.shape[0] * Jc.shape[2])

    def scale(Jc, Jp, r, obs_camera, point_order, point_offsets, camera_scale, point_scale):  # noqa: ANN001, ANN202, ARG001
        return (
            torch.empty_like(Jc),
            torch.empty_like(Jp),
            torch.empty_like(camera_scale),
            torch.empty_like(point_scale),
            torch.empty_like(camera_scale),
            torch.empty_like(point_scale),
            torch.empty((), dtype=torch.bool, device=Jc.device),
        )

    def minimize(cameras, points, *rest):  # noqa: ANN001, ANN002, ANN202, ARG001
        iterations = torch.library.get_ctx().new_dynamic_size()  # the solve decides
        history = cameras.new_empty(iterations, 10, dtype=torch.float64)
        return torch.empty_like(cameras), torch.empty_like(points), history, cameras.new_empty(5, dtype=torch.float64)

    def structure(camera_index, point_index, camera_fixed, point_fixed, seen_cameras=None):  # noqa: ANN001, ANN202, ARG001
        ctx = torch.library.get_ctx()
        num_obs = camera_index.shape[0]
        free_cameras, free_points, ordered = ctx.new_dynamic_size(), ctx.new_dynamic_size(), ctx.new_dynamic_size()
        longs = {"dtype": torch.int64, "device": camera_index.device}
        return [
            torch.empty(camera_fixed.shape[0], **longs),
            torch.empty(point_fixed.shape[0], **longs),
            torch.empty(num_obs, **longs),
            torch.empty(num_obs, **longs),
            torch.empty(ordered, **longs),
            torch.empty(free_points + 1, **longs),
            torch.empty(num_obs, dtype=torch.bool, device=camera_index.device),
            torch.empty(free_cameras, **longs),
            torch.empty(free_points, **longs),
            torch.empty(4, **longs),
        ]

    def count_behind(cameras, points, camera_index, point_index, sign):  # noqa: ANN001, ANN202, ARG001
        return torch.empty((), dtype=torch.int64, device=cameras.device)

    def find_bad_inputs(cameras, points, observations, camera_index, point_index):  # noqa: ANN001, ANN202, ARG001
        return torch.empty(8, dtype=torch.int64, device=cameras.device)

    for name, fake in (
        ("minimize", minimize),
        ("structure", structure),
        ("count_behind", count_behind),
        ("find_bad_inputs", find_bad_inputs),
        ("eliminate", eliminate),
        ("eliminate_pairs", eliminate_pairs),
        ("back_substitute", back_substitute),
        ("schur_matvec", schur_matvec),
        ("scale", scale),
    ):
        torch.library.register_fake(f"torch_imgeom::ba_{name}", fake)


def register_refine_fakes() -> None:
    """Fake kernels of ``refine_pose``'s ops (``csrc/refine_kernels.cpp``): the solve and the
    implicit backward's Hessian and pullback."""

    def solve(x0, X, x, keep, mask, loss, loss_scale, options):  # noqa: ANN001, ANN202, ARG001
        B = x0.shape[0]
        counts = x0.new_empty(B, dtype=torch.int64)
        return torch.empty_like(x0), x0.new_empty(B), x0.new_empty(B), counts, torch.empty_like(counts)

    def hessian(pose, index, X, x, keep, loss, loss_scale):  # noqa: ANN001, ANN202, ARG001
        K = pose.shape[0]
        return pose.new_empty(K), pose.new_empty(K, 6), pose.new_empty(K, 6, 6)

    def pullback(pose, index, X, x, keep, loss, loss_scale, lam, cost_bar):  # noqa: ANN001, ANN202, ARG001
        return torch.empty_like(X), torch.empty_like(x), torch.empty_like(keep), pose.new_empty(pose.shape[0])

    for name, fake in (("lm", solve), ("hessian", hessian), ("pullback", pullback)):
        torch.library.register_fake(f"torch_imgeom::refine_pose_{name}", fake)


if LOADED:
    register_bundle_adjustment_fakes()
    register_refine_fakes()
