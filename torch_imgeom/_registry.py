"""The table of operations: for each, its argument shapes and its math on the torch path.

Every topic module registers its ops here; ``_dispatch`` reads the table to validate
arguments, pick a backend and call it, so the public functions stay one line each.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from ._function import JvpFn, ValueFn, VjpFn, analytic_function

JacobiansFn = Callable[..., tuple[torch.Tensor, ...]]
ExtraCheck = Callable[[str, Sequence[torch.Tensor]], None]


@dataclass(frozen=True)
class Op:
    """One operation of the library.

    Attributes:
        name: public name, the same in ``torch_imgeom`` and ``torch_imgeom.jacobians``.
        args: (argument name, trailing shape) per tensor input, in order. ``None`` in a
            trailing shape accepts any size; ``shown`` gives how messages print it.
        value: the plain value on the torch path.
        vjp: analytic vector-Jacobian product, see ``analytic_function``.
        jvp: analytic Jacobian-vector product.
        jacobians: ``(value, J_1, ..., J_k)`` on the torch path.
        function / traceable_function: the autograd.Function in eager mode (with forward
            mode) and under ``torch.compile`` (without: Dynamo cannot trace a custom jvp).
        extra_check: further shape rules (e.g. ``n >= 2``), raising ValueError.
        value_dims: number of trailing (non-batch) dims of the value.
        elementwise: the op maps each entry alone; its "Jacobian" is the derivative
            with the input's shape.
    """

    name: str
    args: tuple[tuple[str, tuple[int | None, ...]], ...]
    value: ValueFn
    vjp: VjpFn
    jvp: JvpFn
    jacobians: JacobiansFn
    shown: dict[str, tuple[int | str, ...]] = field(default_factory=dict)
    extra_check: ExtraCheck | None = None
    value_dims: int = 1
    elementwise: bool = False
    function: type[torch.autograd.Function] = field(init=False)
    traceable_function: type[torch.autograd.Function] = field(init=False)

    def __post_init__(self) -> None:
        class_name = "".join(part.title() for part in self.name.split("_")) + "Function"
        object.__setattr__(self, "function", analytic_function(class_name, self.value, self.vjp, self.jvp))
        # The same Function without forward mode, for torch.compile (Dynamo rejects a custom jvp).
        object.__setattr__(
            self, "traceable_function", analytic_function(class_name + "Traceable", self.value, self.vjp, None)
        )


OPS: dict[str, Op] = {}


def register(op: Op) -> Op:
    """Add ``op`` to the table and return it."""
    OPS[op.name] = op
    return op
