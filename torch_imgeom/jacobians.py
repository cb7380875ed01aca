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

The functions are made from the ops' declarations (``Op.jacobians_doc`` is each one's
docstring); this module lists the topic modules whose ops it exposes.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import torch

from . import affine, homogeneous, norm, projection, rotation, scalar
from ._op import Op

TOPICS = (scalar, homogeneous, projection, affine, norm, rotation)


def _entry(op: Op) -> Callable[..., tuple[torch.Tensor, ...]]:
    def jacobians(*inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return op.explicit_jacobians(*inputs)

    jacobians.__name__ = jacobians.__qualname__ = op.name
    jacobians.__module__ = __name__
    jacobians.__doc__ = op.jacobians_doc
    jacobians.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [inspect.Parameter(a.name, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=torch.Tensor) for a in op.args],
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
