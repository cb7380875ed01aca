"""Explicit batched Jacobians, for Gauss-Newton and Levenberg-Marquardt users.

Each function has the name of the op in ``torch_imgeom`` and returns
``(value, J_1, ..., J_k)``: one Jacobian per tensor input, in argument order, each of
shape ``(*, out_dim, in_dim)`` over the broadcast batch shape. Matrix inputs are
flattened row by row (``p = vec(P^T)``), as in the seed. ``sinc`` is elementwise and
returns its derivative with ``x``'s shape; ``vector_norm`` gives ``(*, 1, n)``.

The results are fresh, contiguous and writable (never views of the inputs). An entry that
is zero for every input (a structural zero, e.g. the off-diagonal blocks of ``J_P``) is
exactly 0 even where the inputs are not finite; every other entry follows IEEE arithmetic.
The Jacobians are differentiable (``torch.func.jvp``/``jacfwd``/``jacrev`` of them, or
autograd): their derivatives are taken of the torch-path formulas.

Every function takes ``out=(value, J_1, ..., J_k)``, keyword only: the results written into
the caller's tensors, which a Gauss-Newton or LM loop allocates once and reuses. A large fresh
result costs page faults on its first write: the rotation matrix's ``J`` at N = 1e6 took 30-413 ms
fresh across runs and 34 ms into reused buffers (``benchmarks/ops/results.md``, ``jac out=``).
``out=`` results are not differentiable: an input that requires grad (under grad mode), a dual
tensor or a ``torch.func`` transform raises.

Example:
    >>> import torch
    >>> from torch_imgeom import jacobians
    >>> omega, v = torch.zeros(2, 3), torch.tensor([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    >>> buffers = tuple(torch.empty_like(r) for r in jacobians.rotate_angle_axis(omega, v))
    >>> value, J_omega, J_v = jacobians.rotate_angle_axis(omega, v, out=buffers)
    >>> value is buffers[0], torch.equal(J_v, torch.eye(3).expand(2, 3, 3))
    (True, True)

The functions are made from the ops' declarations (``Op.jacobians_doc`` is each one's
docstring); this module lists the topic modules whose ops it exposes.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence

import torch

from . import affine, cameras, homogeneous, norm, projection, rotation, scalar
from ._op import Op

TOPICS = (scalar, homogeneous, projection, affine, norm, rotation, cameras)


_POSITIONAL = inspect.Parameter.POSITIONAL_OR_KEYWORD
_OUT_ANNOTATION = "Sequence[torch.Tensor] | None"


def _with_out_arg(op: Op) -> str:
    """The op's docstring with the ``out`` argument every Jacobian function takes."""
    names = ", ".join(op.result_names)
    line = (
        f"        out: optional ``({names})`` to write the results into (keyword only): contiguous\n"
        "            tensors of exactly the results' shapes and dtype, sharing no memory with the\n"
        "            inputs or one another; returned as given. Not differentiable.\n"
    )
    doc = op.jacobians_doc
    at = doc.find("\n\n    Returns:")
    if at < 0:
        raise ValueError(f"{op.name}: jacobians_doc has no Returns section to put 'out' before")
    return doc[:at] + "\n" + line.rstrip("\n") + doc[at:]


def _entry(op: Op) -> Callable[..., tuple[torch.Tensor, ...]]:
    def jacobians(*inputs: torch.Tensor, out: Sequence[torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
        return op.explicit_jacobians(*inputs, out=out)

    jacobians.__name__ = jacobians.__qualname__ = op.name
    jacobians.__module__ = __name__
    jacobians.__doc__ = _with_out_arg(op)
    jacobians.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [
            *(inspect.Parameter(a.name, _POSITIONAL, annotation=torch.Tensor) for a in op.args),
            inspect.Parameter("out", inspect.Parameter.KEYWORD_ONLY, default=None, annotation=_OUT_ANNOTATION),
        ],
        return_annotation=tuple[torch.Tensor, ...],
    )
    return jacobians


def __getattr__(name: str) -> Callable[..., tuple[torch.Tensor, ...]]:
    # Only for type checkers (every function is in this module's namespace): they see each
    # ``jacobians.<op>`` as a function of tensors returning a tuple of tensors.
    raise AttributeError(f"module 'torch_imgeom.jacobians' has no attribute {name!r}")


__all__: list[str] = []
for _topic in TOPICS:
    for _value in vars(_topic).values():
        if isinstance(_value, Op):
            globals()[_value.name] = _entry(_value)
            __all__.append(_value.name)
