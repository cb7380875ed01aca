"""Input validation shared by every public function.

Errors name the function, the argument, what it got and what was expected:
ValueError for shapes, TypeError for types and dtypes, ValueError for devices.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def _fmt_shape(shape: Sequence[int]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _fmt_expected(tail: Sequence[int | str]) -> str:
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
    fn: str, name: str, x: torch.Tensor, tail: Sequence[int | None], what: Sequence[int | str] | None = None
) -> None:
    """Check the trailing dimensions of ``x``; ``None`` in ``tail`` accepts any size."""
    shown = what if what is not None else ["n" if t is None else t for t in tail]
    if x.dim() < len(tail) or any(
        t is not None and s != t for s, t in zip(x.shape[x.dim() - len(tail) :], tail, strict=True)
    ):
        raise ValueError(f"{fn}: argument '{name}' must have shape {_fmt_expected(shown)}, got {_fmt_shape(x.shape)}")


def check_same_dtype_device(fn: str, tensors: dict[str, torch.Tensor]) -> None:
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


def broadcast_batch(fn: str, batches: dict[str, tuple[int, ...]]) -> torch.Size:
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
                shown = ", ".join(f"'{k}' {_fmt_shape(v)}" for k, v in batches.items())
                raise ValueError(f"{fn}: batch shapes do not broadcast: {shown}")
            out[i] = size
    return torch.Size(out)


def validate(
    fn: str, specs: dict[str, tuple[object, Sequence[int | None]]], what: dict[str, Sequence[int | str]] | None = None
) -> torch.Size:
    """Validate every argument and return the broadcast batch shape.

    Args:
        fn: public function name, for the messages.
        specs: argument name -> (value, trailing shape). ``None`` in a trailing shape
            accepts any size there.
        what: optional argument name -> trailing shape as shown in messages.

    Returns:
        The broadcast batch shape of all arguments.
    """
    tensors: dict[str, torch.Tensor] = {}
    batches: dict[str, tuple[int, ...]] = {}
    for name, (x, tail) in specs.items():
        t = check_tensor(fn, name, x)
        check_trailing(fn, name, t, tail, (what or {}).get(name))
        tensors[name] = t
        batches[name] = tuple(t.shape[: t.dim() - len(tail)])
    check_same_dtype_device(fn, tensors)
    return broadcast_batch(fn, batches)
