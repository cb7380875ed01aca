"""Which implementation runs: the C++ extension or the pure-torch path.

The backend asked for is the innermost ``use_backend(...)`` *of the calling thread* (like
``torch.no_grad``), else ``TORCH_IMGEOM_BACKEND`` (the process default, read at each call),
else ``auto``:

- ``auto``: C++ when the extension loaded and every tensor is on the CPU in float32 or
  float64; the torch path otherwise (other devices, other dtypes, no extension).
- ``torch``: always the torch path.
- ``cpp``: always C++; an error when the extension is missing or the inputs cannot run
  there (never a silent fallback).

``Op.runs_on_cpp`` (``_op.py``) is the one place that applies this rule to a call.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pathlib
import threading
from collections.abc import Iterator, Sequence

import torch

BACKENDS = ("auto", "torch", "cpp")
CPP_DTYPES = (torch.float32, torch.float64)


def _load_extension() -> str | None:
    """Import ``torch_imgeom._C`` (which registers its ops); the reason it failed, or None."""
    package = pathlib.Path(__file__).resolve().parent
    if not list(package.glob("_C.*")) and not list(package.glob("_C*.so")):
        return (
            f"the extension file torch_imgeom/_C*.so is missing from {package} "
            "(installed with TORCH_IMGEOM_NO_EXT=1, or its build failed)"
        )
    try:
        importlib.import_module("torch_imgeom._C")
    except (ImportError, OSError) as error:
        text = str(error)
        if "undefined symbol" in text or "version" in text.lower():
            return f"torch_imgeom._C was built against another torch than {torch.__version__} ({text})"
        return f"torch_imgeom._C failed to load: {type(error).__name__}: {text}"
    return None


LOAD_ERROR: str | None = _load_extension()
LOADED: bool = LOAD_ERROR is None


class _ThreadState(threading.local):
    def __init__(self) -> None:
        self.stack: list[str] = []


_state = _ThreadState()


def has_cpp_extension() -> bool:
    """Whether the C++ extension ``torch_imgeom._C`` is loaded.

    Example:
        >>> import torch_imgeom
        >>> isinstance(torch_imgeom.has_cpp_extension(), bool)
        True
    """
    return LOADED


def cpp_extension_error() -> str | None:
    """Why ``torch_imgeom._C`` did not load, or None when it did.

    The text says whether the extension file is missing (installed without it, or its build
    failed), was built against another torch, or failed to load for another reason.

    Example:
        >>> import torch_imgeom
        >>> torch_imgeom.cpp_extension_error() is None or not torch_imgeom.has_cpp_extension()
        True
    """
    return LOAD_ERROR


def missing_extension(what: str) -> RuntimeError:
    """The error for asking for C++ without the extension."""
    return RuntimeError(
        f"{what}: the C++ extension torch_imgeom._C is not available ({LOAD_ERROR}); "
        "rebuild with `pip install --no-build-isolation -e .` (TORCH_IMGEOM_FORCE_EXT=1 shows the compiler error)"
    )


def current_backend() -> str:
    """The backend asked for in this thread: innermost ``use_backend``, else ``TORCH_IMGEOM_BACKEND``, else auto.

    Example:
        >>> import torch_imgeom
        >>> with torch_imgeom.use_backend("torch"):
        ...     torch_imgeom.current_backend()
        'torch'
    """
    name = _state.stack[-1] if _state.stack else os.environ.get("TORCH_IMGEOM_BACKEND", "auto")
    if name not in BACKENDS:
        raise ValueError(f"TORCH_IMGEOM_BACKEND must be one of {BACKENDS}, got {name!r}")
    if name == "cpp" and not LOADED:
        raise missing_extension("backend 'cpp'")
    return name


def backend_report(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str:
    """What a call of this thread runs on for tensors of ``device`` and ``dtype``, and why.

    ``current_backend()`` is the request ('auto' by default); this is its outcome for an op with a
    C++ kernel: ``'cpp (...)'`` when the kernels run, else ``'torch (...)'`` with the reason (asked
    for, the extension missing and why, another device or dtype). Every op of the paper has a C++
    kernel; ``Op.runs_on_cpp`` applies the same rule to each call.

    Args:
        device: the device of the tensors the call gets.
        dtype: their dtype.

    Returns:
        One line, starting with the backend that runs: ``'cpp'`` or ``'torch'``.

    Raises:
        TypeError: backend 'cpp' was asked for, and ``device``/``dtype`` cannot run there (as a call
            raises); or ``dtype`` is not a ``torch.dtype``, or ``device`` not a str or ``torch.device``.

    Example:
        >>> import torch, torch_imgeom
        >>> with torch_imgeom.use_backend("torch"):
        ...     torch_imgeom.backend_report()
        "torch (use_backend('torch') or TORCH_IMGEOM_BACKEND=torch asked for it)"
        >>> torch_imgeom.backend_report(dtype=torch.float16).startswith("torch (")
        True
    """
    if not isinstance(dtype, torch.dtype):
        raise TypeError(f"backend_report: dtype must be a torch.dtype, got {dtype!r} ({type(dtype).__name__})")
    if not isinstance(device, (str, torch.device)):
        raise TypeError(f"backend_report: device must be a str or torch.device, got {type(device).__name__}")
    requested = current_backend()
    where = torch.device(device)
    if requested == "torch":
        return "torch (use_backend('torch') or TORCH_IMGEOM_BACKEND=torch asked for it)"
    if requested == "auto" and not LOADED:
        return f"torch (auto, the C++ extension is not loaded: {LOAD_ERROR})"
    if not cpp_supports(where, dtype):
        if requested == "cpp":  # as the call itself would
            raise TypeError(f"backend 'cpp' runs CPU tensors of dtype float32 or float64, got {dtype} on {where}")
        return f"torch (auto: the C++ kernels run CPU float32 and float64, not {dtype} on {where})"
    how = "asked for" if requested == "cpp" else "auto"
    return f"cpp ({how}: torch_imgeom._C loaded, {dtype} on {where})"


@contextlib.contextmanager
def use_backend(name: str) -> Iterator[None]:
    """Run the enclosed calls of this thread on backend ``name`` ('auto', 'torch' or 'cpp').

    Thread-local, like ``torch.no_grad``: other threads keep their own choice.

    Example:
        >>> import torch, torch_imgeom
        >>> with torch_imgeom.use_backend("torch"):
        ...     torch_imgeom.sinc(torch.zeros(1))
        tensor([1.])
    """
    if name not in BACKENDS:
        raise ValueError(f"use_backend: name must be one of {BACKENDS}, got {name!r}")
    if name == "cpp" and not LOADED:
        raise missing_extension("use_backend('cpp')")
    _state.stack.append(name)
    try:
        yield
    finally:
        _state.stack.pop()


def cpp_supports(device: torch.device, dtype: torch.dtype) -> bool:
    """The C++ kernels take CPU tensors of float32 or float64."""
    return device.type == "cpu" and dtype in CPP_DTYPES


def cpp_can_run(inputs: Sequence[torch.Tensor]) -> bool:
    """Whether every input is a tensor the C++ kernels take (``cpp_supports``)."""
    return all(cpp_supports(x.device, x.dtype) for x in inputs)


def runs_on_cpp(fn: str, inputs: Sequence[torch.Tensor], has_kernel: bool) -> bool:
    """The decision, for validated inputs of op ``fn``: C++ kernel (True) or torch path (False)."""
    backend = current_backend()
    if backend == "torch":
        return False
    if backend == "auto":
        return LOADED and has_kernel and cpp_can_run(inputs)
    if not has_kernel:  # 'cpp' asked for explicitly
        raise RuntimeError(f"{fn}: backend 'cpp' was asked for, but this op has no C++ kernel; use 'auto' or 'torch'")
    if not cpp_can_run(inputs):
        got = ", ".join(f"{x.dtype} on {x.device}" for x in inputs)
        raise TypeError(
            f"{fn}: backend 'cpp' runs CPU tensors of dtype float32 or float64, got {got}; "
            "use backend 'auto' or 'torch' for other devices and dtypes"
        )
    return True


@contextlib.contextmanager
def threads_for_kernels(active: bool) -> Iterator[None]:
    """Within: this thread's torch ops on one thread, this library's C++ kernels on the threads
    torch had here.

    For loops of many mid-sized ops (bundle adjustment): with OpenMP every torch op ends at a
    barrier that waits for a descheduled thread whenever another process holds a core (2
    threads ran 3x slower than 1); the kernels' own pool (``csrc/imgeom_parallel.h``) never
    waits for a late thread. Only the calling thread's counts change (OpenMP's, MKL's local one,
    the kernels' override): ``torch.set_num_threads`` would also change the count that threads
    start from, and a thread whose first torch op ran during another thread's solve kept 1 for
    good, so its own solves chunked their sums otherwise and gave other bits than the same solve
    on the main thread. A no-op when not ``active`` or with one thread.
    """
    if not active or not LOADED:
        yield
        return
    threads = torch.get_num_threads()  # this thread's: a new thread starts from the process's
    if threads <= 1:
        yield
        return
    ops = torch.ops.torch_imgeom
    previous = ops._set_torch_threads_here(1, 1)
    previous_kernels = ops._set_kernel_threads(threads)  # a per-thread override (csrc/imgeom_parallel.h)
    try:
        yield
    finally:
        ops._set_kernel_threads(previous_kernels)
        ops._set_torch_threads_here(*previous)
