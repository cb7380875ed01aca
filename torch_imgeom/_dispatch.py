"""The one place that validates arguments and decides which implementation runs.

Today every op runs on the pure-torch path (``_registry.OPS``). The C++ extension plugs
in here, behind the same public functions.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch

from ._checks import validate
from ._registry import OPS, Op


def _checked(name: str, inputs: tuple[torch.Tensor, ...]) -> tuple[Op, torch.Size]:
    op = OPS[name]
    specs = {arg: (x, tail) for (arg, tail), x in zip(op.args, inputs, strict=True)}
    batch = validate(name, specs, op.shown)
    if op.extra_check is not None:
        op.extra_check(name, inputs)
    return op, batch


def apply(name: str, *inputs: torch.Tensor) -> torch.Tensor:
    """Validate and evaluate op ``name`` with its analytic backward."""
    op, _ = _checked(name, inputs)
    return op.function.apply(*inputs)


def jacobians(name: str, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Validate and return ``(value, J_1, ..., J_k)``, each over the broadcast batch shape."""
    op, batch = _checked(name, inputs)
    value, *jacs = op.jacobians(*inputs)
    if op.elementwise:
        return (value, *jacs)
    value = value.expand((*batch, *value.shape[value.dim() - op.value_dims :]))
    return (value, *(j.expand(*batch, *j.shape[-2:]) for j in jacs))


# --- backend choice ------------------------------------------------------------------

_BACKENDS = ("auto", "torch", "cpp")
_override: list[str] = []


def has_cpp_extension() -> bool:
    """Whether the C++ extension ``torch_imgeom._C`` is loaded (not built yet: False)."""
    return False


def current_backend() -> str:
    """The backend asked for: the innermost ``use_backend``, else ``TORCH_IMGEOM_BACKEND``, else auto."""
    name = _override[-1] if _override else os.environ.get("TORCH_IMGEOM_BACKEND", "auto")
    if name not in _BACKENDS:
        raise ValueError(f"TORCH_IMGEOM_BACKEND must be one of {_BACKENDS}, got {name!r}")
    if name == "cpp" and not has_cpp_extension():
        raise RuntimeError("backend 'cpp' was asked for but the C++ extension torch_imgeom._C is not available")
    return name


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[None]:
    """Run the enclosed calls on backend ``name`` ('auto', 'torch' or 'cpp').

    Example:
        >>> import torch, torch_imgeom
        >>> with torch_imgeom.use_backend("torch"):
        ...     torch_imgeom.sinc(torch.zeros(1))
        tensor([1.])
    """
    if name not in _BACKENDS:
        raise ValueError(f"use_backend: name must be one of {_BACKENDS}, got {name!r}")
    if name == "cpp" and not has_cpp_extension():
        raise RuntimeError("use_backend('cpp'): the C++ extension torch_imgeom._C is not available")
    _override.append(name)
    try:
        yield
    finally:
        _override.pop()
