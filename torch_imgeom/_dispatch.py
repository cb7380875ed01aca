"""The one place that validates arguments and decides which implementation runs.

Two implementations sit behind every public function: the C++ kernels of the extension
``torch_imgeom._C`` (``_cpp``) and the pure-torch path (``_registry.OPS``). The backend
asked for is the innermost ``use_backend(...)``, else ``TORCH_IMGEOM_BACKEND``, else
``auto``:

- ``auto``: C++ when the extension loaded and every tensor is on the CPU in float32 or
  float64; the torch path otherwise (other devices, other dtypes, no extension).
- ``torch``: always the torch path.
- ``cpp``: always C++; an error when the extension is missing or the inputs cannot run
  there (never a silent fallback).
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
    if _runs_on_cpp(name, inputs):
        return _cpp_module().apply(name, *inputs)
    if torch.compiler.is_compiling():
        return op.traceable_function.apply(*inputs)
    return op.function.apply(*inputs)


def jacobians(name: str, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Validate and return ``(value, J_1, ..., J_k)``, each over the broadcast batch shape."""
    op, batch = _checked(name, inputs)
    if _runs_on_cpp(name, inputs):
        return _cpp_module().jacobians(name, *inputs)
    value, *jacs = op.jacobians(*inputs)
    if op.elementwise:
        return (value, *jacs)
    value = value.expand((*batch, *value.shape[value.dim() - op.value_dims :]))
    return (value, *(j.expand(*batch, *j.shape[-2:]) for j in jacs))


# --- backend choice ------------------------------------------------------------------

_BACKENDS = ("auto", "torch", "cpp")
_override: list[str] = []


_CPP_DTYPES = (torch.float32, torch.float64)


def _cpp_module():  # noqa: ANN202
    # Imported on first use: torch_imgeom/__init__.py loads it after every op is registered.
    from . import _cpp

    return _cpp


def has_cpp_extension() -> bool:
    """Whether the C++ extension ``torch_imgeom._C`` is loaded.

    Example:
        >>> import torch_imgeom
        >>> isinstance(torch_imgeom.has_cpp_extension(), bool)
        True
    """
    return _cpp_module().LOADED


def cpp_extension_error() -> str | None:
    """Why ``torch_imgeom._C`` did not load (the import error), or None when it did.

    Example:
        >>> import torch_imgeom
        >>> torch_imgeom.cpp_extension_error() is None or not torch_imgeom.has_cpp_extension()
        True
    """
    return _cpp_module().LOAD_ERROR


def _missing_extension(what: str) -> RuntimeError:
    return RuntimeError(
        f"{what}: the C++ extension torch_imgeom._C is not available ({cpp_extension_error()}); "
        "rebuild with `pip install --no-build-isolation -e .` (TORCH_IMGEOM_FORCE_EXT=1 shows the compiler error)"
    )


def _cpp_can_run(inputs: tuple[torch.Tensor, ...]) -> bool:
    return all(x.device.type == "cpu" and x.dtype in _CPP_DTYPES for x in inputs)


def _runs_on_cpp(name: str, inputs: tuple[torch.Tensor, ...]) -> bool:
    """The decision, for validated inputs: C++ kernel (True) or torch path (False)."""
    backend = current_backend()
    if backend == "torch":
        return False
    if backend == "auto":
        return has_cpp_extension() and _cpp_can_run(inputs)
    if not _cpp_can_run(inputs):  # 'cpp' asked for explicitly
        got = ", ".join(f"{x.dtype} on {x.device}" for x in inputs)
        raise TypeError(
            f"{name}: backend 'cpp' runs CPU tensors of dtype float32 or float64, got {got}; "
            "use backend 'auto' or 'torch' for other devices and dtypes"
        )
    return True


def current_backend() -> str:
    """The backend asked for: the innermost ``use_backend``, else ``TORCH_IMGEOM_BACKEND``, else auto."""
    name = _override[-1] if _override else os.environ.get("TORCH_IMGEOM_BACKEND", "auto")
    if name not in _BACKENDS:
        raise ValueError(f"TORCH_IMGEOM_BACKEND must be one of {_BACKENDS}, got {name!r}")
    if name == "cpp" and not has_cpp_extension():
        raise _missing_extension("backend 'cpp'")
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
        raise _missing_extension("use_backend('cpp')")
    _override.append(name)
    try:
        yield
    finally:
        _override.pop()
