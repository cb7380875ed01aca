"""Input validation shared by every public function.

Errors name the function, the argument, what it got and what was expected: ValueError for
shapes and devices, TypeError for types and dtypes. The C++ kernels check raw-op calls with
the same words (``csrc/imgeom_ops.h``); ``tests/test_contracts.py`` compares the two.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch

#: A trailing dimension: a fixed size, or a symbol (a name such as "n") that every argument
#: of one call must agree on.
Dim = int | str


@dataclass(frozen=True)
class Arg:
    """A tensor argument: its name and its trailing (non-batch) shape.

    Attributes:
        name: the parameter name, as in the public signature and the messages.
        tail: trailing dimensions; a ``str`` is a symbol bound by its first use.
    """

    name: str
    tail: tuple[Dim, ...]


@dataclass(frozen=True)
class Signature:
    """The tensor arguments of an op and the minimum size of each symbol."""

    fn: str
    args: tuple[Arg, ...]
    min_sizes: Mapping[str, int] = field(default_factory=dict)


def fmt_shape(shape: Sequence[int]) -> str:
    """``(2,)``, ``(2, 3)``: how a shape is printed in messages."""
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def fmt_expected(tail: Sequence[Dim]) -> str:
    """``(*, 3)``, ``(*, m, n)``: how an expected trailing shape is printed."""
    return "(" + ", ".join(["*", *(str(t) for t in tail)]) + ")"


def check_tensor(fn: str, name: str, x: object) -> torch.Tensor:
    """Check that ``x`` is a real floating tensor."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{fn}: argument '{name}' must be a torch.Tensor, got {type(x).__name__}")
    if not x.dtype.is_floating_point:
        raise TypeError(
            f"{fn}: argument '{name}' must have a real floating dtype "
            f"(float16, bfloat16, float32, float64), got {x.dtype}"
        )
    return x


def check_trailing(
    fn: str, name: str, x: torch.Tensor, tail: Sequence[int | None], what: Sequence[Dim] | None = None
) -> None:
    """Check the trailing dimensions of ``x``; ``None`` in ``tail`` accepts any size."""
    shown = what if what is not None else ["n" if t is None else t for t in tail]
    if x.dim() < len(tail) or any(
        t is not None and s != t for s, t in zip(x.shape[x.dim() - len(tail) :], tail, strict=True)
    ):
        raise ValueError(f"{fn}: argument '{name}' must have shape {fmt_expected(shown)}, got {fmt_shape(x.shape)}")


def check_same_dtype_device(fn: str, tensors: Mapping[str, torch.Tensor]) -> None:
    """All tensor arguments of one call share a dtype and a device."""
    items = list(tensors.items())
    first_name, first = items[0]
    for name, x in items[1:]:
        if x.dtype != first.dtype:
            raise TypeError(
                f"{fn}: arguments must share one dtype, got '{first_name}' {first.dtype} and '{name}' {x.dtype}"
            )
        if x.device != first.device:
            raise ValueError(
                f"{fn}: arguments must be on one device, got '{first_name}' on {first.device} "
                f"and '{name}' on {x.device}"
            )


def broadcast_batch(fn: str, batches: Mapping[str, tuple[int, ...]]) -> torch.Size:
    """Broadcast the batch shapes (leading dims) of the arguments, or raise a ValueError.

    Plain Python on purpose: ``torch.broadcast_shapes`` costs ~30 us a call (and imports
    sympy, ~0.6 s, on its first), and this runs on every op call.
    """
    ndim = 0
    for shape in batches.values():  # no max(genexpr, default=...): Dynamo cannot trace it
        ndim = max(ndim, len(shape))
    out = [1] * ndim
    for shape in batches.values():
        for i, size in enumerate(shape, start=ndim - len(shape)):
            if size == 1 or size == out[i]:
                continue
            if out[i] != 1:
                shown = ", ".join(f"'{k}' {fmt_shape(v)}" for k, v in batches.items())
                raise ValueError(f"{fn}: batch shapes do not broadcast: {shown}")
            out[i] = size
    return torch.Size(out)


def bind_sizes(signature: Signature, inputs: Sequence[torch.Tensor]) -> dict[str, int]:
    """Check ranks, fixed sizes and symbols of validated tensors; return the symbols' sizes."""
    fn = signature.fn
    sizes: dict[str, int] = {}
    bound_by: dict[str, Arg] = {}
    for arg, x in zip(signature.args, inputs, strict=True):
        tail = arg.tail
        if x.dim() < len(tail):
            raise ValueError(
                f"{fn}: argument '{arg.name}' must have shape {_expected(signature, arg, sizes)}, "
                f"got {fmt_shape(x.shape)}"
            )
        got = x.shape[x.dim() - len(tail) :]
        for dim, size in zip(tail, got, strict=True):
            if isinstance(dim, int):
                if size != dim:
                    raise ValueError(
                        f"{fn}: argument '{arg.name}' must have shape {_expected(signature, arg, sizes)}, "
                        f"got {fmt_shape(x.shape)}"
                    )
            elif dim in sizes:
                if size != sizes[dim]:
                    first = bound_by[dim]
                    first_x = inputs[signature.args.index(first)]
                    raise ValueError(
                        f"{fn}: argument '{arg.name}' must have shape {_expected(signature, arg, sizes)} "
                        f"to match {first.name} {fmt_expected(first_x.shape[first_x.dim() - len(first.tail) :])}, "
                        f"got {fmt_shape(x.shape)}"
                    )
            else:
                minimum = signature.min_sizes.get(dim, 0)
                if size < minimum:
                    raise ValueError(
                        f"{fn}: argument '{arg.name}' must have shape {fmt_expected(tail)} with {dim} >= {minimum}, "
                        f"got {fmt_shape(x.shape)}"
                    )
                sizes[dim] = size
                bound_by[dim] = arg
    return sizes


def _expected(signature: Signature, arg: Arg, sizes: Mapping[str, int]) -> str:
    """The expected shape of ``arg``, with the symbols bound so far replaced by their sizes."""
    shown = [sizes.get(d, d) if isinstance(d, str) else d for d in arg.tail]
    text = fmt_expected(shown)
    minimums = [f"{d} >= {signature.min_sizes[d]}" for d in arg.tail if isinstance(d, str) and d in signature.min_sizes]
    if minimums and not all(isinstance(d, int) or d in sizes for d in arg.tail):
        text += " with " + ", ".join(minimums)
    return text


def validate(signature: Signature, inputs: Sequence[object]) -> tuple[torch.Size, dict[str, int]]:
    """Validate every argument; return the broadcast batch shape and the symbols' sizes."""
    fn = signature.fn
    if len(inputs) != len(signature.args):
        names = ", ".join(a.name for a in signature.args)
        raise TypeError(f"{fn}: takes {len(signature.args)} tensor arguments ({names}), got {len(inputs)}")
    tensors = [check_tensor(fn, arg.name, x) for arg, x in zip(signature.args, inputs, strict=True)]
    sizes = bind_sizes(signature, tensors)
    check_same_dtype_device(fn, {arg.name: x for arg, x in zip(signature.args, tensors, strict=True)})
    batches = {
        arg.name: tuple(x.shape[: x.dim() - len(arg.tail)]) for arg, x in zip(signature.args, tensors, strict=True)
    }
    return broadcast_batch(fn, batches), sizes


def check_bool(fn: str, name: str, value: object) -> bool:
    """A bool argument (not a truthy string or an int)."""
    if not isinstance(value, bool):
        raise TypeError(f"{fn}: argument '{name}' must be a bool, got {value!r}")
    return value


def check_callable(fn: str, name: str, value: object, optional: bool = False) -> None:
    """A function argument (``None`` allowed when ``optional``)."""
    if value is None and optional:
        return
    if not callable(value):
        raise TypeError(f"{fn}: argument '{name}' must be callable, got {type(value).__name__}")


def check_int(fn: str, name: str, value: object, least: int) -> int:
    """An int argument (a bool is not one) of at least ``least``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{fn}: argument '{name}' must be an int, got {value!r}")
    if value < least:
        raise ValueError(f"{fn}: argument '{name}' must be at least {least}, got {value}")
    return value
