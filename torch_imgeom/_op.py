"""An op, declared once: ``Op`` carries everything the library and its tests know about it.

A topic module (``rotation.py``, ...) writes an op's math and declares it::

    ROTATE_ANGLE_AXIS = Op(
        name="rotate_angle_axis",
        args=(Arg("omega", (3,)), Arg("v", (3,))),
        out=(3,),
        value=rotate_value, vjp=rotate_vjp, jacobians=rotate_jacobians,
        reference=reference_rotate, sample=sample_rotate, edges=(...),
        cpp=True,
        jacobians_doc="...",
    )

    def rotate_angle_axis(omega, v):
        return ROTATE_ANGLE_AXIS(omega, v)

Everything else is derived from the record: input validation (``validate``), the choice of
implementation (``__call__`` and ``jacobians``, through ``_backend.runs_on_cpp``), the
autograd Functions (``_function``), the fake kernels and autograd registrations of the C++
ops (``_cpp``), the ``torch_imgeom.jacobians`` functions, the rows of ``verify``, and every
generated test (``tests/op_data.py`` reads the registry: ``tests/test_ops_core.py`` and the
others) and benchmark input.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from . import _backend, _cpp
from ._checks import Arg, Dim, Signature
from ._checks import validate as validate_signature
from ._function import JvpFn, ValueFn, VjpFn, autograd_function, contract_batched, jvp_from_jacobians
from ._function import contract as contract_plain

JacobiansFn = Callable[..., tuple[torch.Tensor, ...]]
#: ``sample(generator, batches) -> inputs``: well-conditioned float64 inputs, one batch
#: shape per argument.
SampleFn = Callable[[torch.Generator, Sequence[tuple[int, ...]]], tuple[torch.Tensor, ...]]
OutFn = Callable[[Mapping[str, int]], tuple[int, ...]]


@dataclass(frozen=True)
class Edge:
    """Edge-case inputs of an op, for ``verify`` and the accuracy tests.

    Attributes:
        label: what edge it probes.
        inputs: float64 tensors (float32-representable, so float32 sees the same numbers).
        second_order: gradgradcheck is meaningful here (twice differentiable, FD usable).
        fd_step: central-difference step, smaller where the op varies on a smaller scale.
        differentiable: the op is differentiable here (not the norm at 0), so every
            composition of ``torch_imgeom._compositions`` can be compared with the reference.
    """

    label: str
    inputs: tuple[torch.Tensor, ...]
    second_order: bool = True
    fd_step: float = 1e-6
    differentiable: bool = True


#: Every declared op, by name, in declaration order.
REGISTRY: dict[str, Op] = {}

#: How many input layouts each op keeps validated (Op.validate); more clear the lot.
_VALIDATED_KEPT = 256
#: The tensor types whose validation is kept (a functorch level's wrapper is a torch.Tensor too).
_PLAIN_TENSORS = (torch.Tensor, torch.nn.Parameter)


@dataclass(eq=False)
class Op:
    """One operation of the library: its declaration, and its entry points.

    Attributes:
        name: public name, the same in ``torch_imgeom`` and ``torch_imgeom.jacobians``.
        args: the tensor arguments with their trailing shapes (symbols bind sizes).
        out: trailing shape of the value: a tuple of ints and symbols, or a function of the
            symbols' sizes.
        value: the value on the torch path, plain differentiable torch ops.
        vjp: the analytic vector-Jacobian product (``_function.VjpFn``).
        jacobians: ``(value, J_1, ..., J_k)`` on the torch path, J_i ``(*, out, in_i)`` at
            the inputs' own batch shapes (broadcast by ``jacobians``); for an elementwise
            op the derivative with the input's shape.
        reference: an independent plain-autograd implementation (different math where
            possible: matrix exponentials, quadrature), for verification only.
        sample: well-conditioned random inputs (``SampleFn``).
        jvp: the analytic Jacobian-vector product; default ``J_i t_i`` from ``jacobians``.
        edges: edge-case inputs (``Edge``), for ``verify`` and the tests.
        kornia: kornia's equivalent of ``value`` where it has one (imports kornia lazily).
        cpp: the C++ extension has kernels for this op (``IMGEOM_OP`` in ``csrc/``).
        min_sizes: the least size of each symbol (``{"n": 2}``).
        elementwise: the op maps each entry alone; its Jacobian is the derivative, with the
            input's shape.
        k32: float32 results stay within ``k32 * eps32 * (1 + |ref|)`` of float64 on
            ``sample`` inputs (a measured condition factor, see the accuracy tests).
        k64: the same for float64 against the reference (which has its own few-ulp error).
        jacobians_doc: the docstring of ``torch_imgeom.jacobians.<name>``.
        matrix: how much of the generated transform matrix (tests/test_transforms.py) runs on
            the op: ``"full"``, or ``"core"`` (``CORE_COMPOSITIONS``) for an op made by a factory
            whose shared code a ``"full"`` sibling runs the whole matrix on (the camera models).
    """

    name: str
    args: tuple[Arg, ...]
    out: tuple[Dim, ...] | OutFn
    value: ValueFn
    vjp: VjpFn
    jacobians: JacobiansFn
    reference: Callable[..., torch.Tensor]
    sample: SampleFn
    jvp: JvpFn | None = None
    edges: tuple[Edge, ...] = ()
    kornia: Callable[..., torch.Tensor | None] | None = None
    cpp: bool = False
    min_sizes: Mapping[str, int] = field(default_factory=dict)
    elementwise: bool = False
    k32: float = 16.0
    k64: float = 64.0
    jacobians_doc: str = ""
    matrix: str = "full"

    def __post_init__(self) -> None:
        if self.name in REGISTRY:
            raise ValueError(f"an op named {self.name!r} is already declared")
        if self.matrix not in ("full", "core"):
            raise ValueError(f"{self.name}: matrix must be 'full' or 'core', got {self.matrix!r}")
        self.signature = Signature(self.name, self.args, self.min_sizes)
        self.tail_dims = tuple(len(a.tail) for a in self.args)
        #: validate's results by the inputs' (shape, dtype, device), which alone decide them
        self._validated: dict[tuple, tuple[torch.Size, dict[str, int]]] = {}
        #: the JVP in use: the declared one, else J_i t_i from ``jacobians``.
        self.jvp_fn: JvpFn = self.jvp if self.jvp is not None else self._jvp_from_jacobians
        class_name = "".join(part.title() for part in self.name.split("_")) + "Function"
        self.function = autograd_function(class_name, self.value, self.vjp, self.jvp_fn, self.tail_dims)
        # Without forward mode, for torch.compile: Dynamo cannot trace a custom jvp.
        self.traceable_function = autograd_function(class_name + "Traceable", self.value, self.vjp, None, ())
        self.cpp_function: type[torch.autograd.Function] | None = None
        if self.cpp and _backend.LOADED:
            if not hasattr(torch.ops.torch_imgeom, self.name):
                raise RuntimeError(f"op {self.name!r} is declared with cpp=True but torch_imgeom._C has no kernel")
            _cpp.register(self)
            self.cpp_function = _cpp.cpp_function(self)
        REGISTRY[self.name] = self

    # --- shapes ------------------------------------------------------------------------

    @property
    def out_tail_symbols(self) -> tuple[Dim, ...]:
        """The value's trailing shape as declared (ops with a computed shape: its rank only)."""
        if callable(self.out):
            return tuple("?" for _ in self.out(_AnySizes()))
        return self.out

    def out_tail(self, sizes: Mapping[str, int]) -> tuple[int, ...]:
        """The value's trailing shape for the symbols' sizes of a call."""
        if callable(self.out):
            return tuple(self.out(sizes))
        return tuple(d if isinstance(d, int) else sizes[d] for d in self.out)

    def in_tail(self, i: int, sizes: Mapping[str, int]) -> tuple[int, ...]:
        """Trailing shape of input ``i``."""
        return tuple(d if isinstance(d, int) else sizes[d] for d in self.args[i].tail)

    def result_tails(self, sizes: Mapping[str, int]) -> list[tuple[int, ...]]:
        """Trailing shapes of ``(value, J_1, ..., J_k)``."""
        out = self.out_tail(sizes)
        if self.elementwise:
            return [out] + [self.in_tail(i, sizes) for i in range(len(self.args))]
        rows = math.prod(out)
        return [out] + [(rows, math.prod(self.in_tail(i, sizes))) for i in range(len(self.args))]

    # --- entry points ------------------------------------------------------------------

    def validate(self, inputs: Sequence[object]) -> tuple[torch.Size, dict[str, int]]:
        """Check the arguments (ValueError / TypeError naming them); batch shape and sizes.

        Valid inputs' results are kept by their tensors' (shape, dtype, device), which alone
        decide them (the checks were a third of a 19-point call: 15 of 49 us). An error is never
        kept; tracing (Dynamo; fake tensors, other subclasses, symbolic sizes) checks every call.
        """
        if not all(type(x) in _PLAIN_TENSORS for x in inputs) or torch.compiler.is_compiling():
            return validate_signature(self.signature, inputs)
        key = tuple((x.shape, x.dtype, x.device) for x in inputs)  # type: ignore[attr-defined]
        try:
            found = self._validated.get(key)
        except TypeError:  # symbolic sizes (an AOT trace's plain tensors): not hashable
            return validate_signature(self.signature, inputs)
        if found is None:
            found = validate_signature(self.signature, inputs)
            if len(self._validated) >= _VALIDATED_KEPT:
                self._validated.clear()
            self._validated[key] = found
        return found[0], dict(found[1])

    def runs_on_cpp(self, inputs: Sequence[torch.Tensor]) -> bool:
        """C++ kernel or torch path, for validated inputs (see ``_backend``)."""
        return _backend.runs_on_cpp(self.name, inputs, self.cpp)

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        """Validate and evaluate, differentiable by the analytic backward and forward rules."""
        self.validate(inputs)
        compiling = torch.compiler.is_compiling()
        if self.runs_on_cpp(inputs):
            # Dynamo traces the dispatcher op (fake kernel, registered autograd); with nothing to
            # differentiate (no_grad, no transform, no tangent), the kernel without the Function
            # around it (0.3-0.8 ms less per call: a solver's setup, inference)
            if compiling:
                return _cpp.raw(self.name)(*inputs)
            if not _cpp.needs_torch_formula(inputs):
                return _cpp.undifferentiated(self.name)(*inputs)
            return self.cpp_function.apply(*inputs)  # type: ignore[union-attr]
        if compiling:
            if torch.is_grad_enabled() and any(x.requires_grad for x in inputs):
                return self.traceable_function.apply(*_distinct(inputs))
            return self.value(*inputs)  # nothing to differentiate: the plain formula, for Inductor
        return self.function.apply(*inputs)

    @property
    def result_names(self) -> tuple[str, ...]:
        """Names of ``(value, J_1, ..., J_k)``: ``value``, then ``J_<argument>`` per input."""
        return ("value", *(f"J_{a.name}" for a in self.args))

    def explicit_jacobians(
        self, *inputs: torch.Tensor, out: Sequence[torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, ...]:
        """Validate and return ``(value, J_1, ..., J_k)``, fresh and contiguous, over the batch,
        or written into ``out`` (see ``_jacobians_into``)."""
        batch, sizes = self.validate(inputs)
        if out is not None:
            return self._jacobians_into(inputs, out, batch, sizes)
        if self.runs_on_cpp(inputs):
            if torch.compiler.is_compiling():
                return tuple(_cpp.raw(f"{self.name}_jacobians")(*inputs))
            if not _cpp.needs_torch_formula(inputs):
                return tuple(_cpp.undifferentiated(f"{self.name}_jacobians")(*inputs))
        return self._shaped(self.jacobians(*inputs), batch, sizes)

    def _jacobians_into(
        self, inputs: Sequence[torch.Tensor], out: Sequence[torch.Tensor], batch: torch.Size, sizes: Mapping[str, int]
    ) -> tuple[torch.Tensor, ...]:
        """``out=``: the results written into the caller's tensors (an LM loop reuses its buffers:
        no allocation, no fresh pages), returned as a tuple of those tensors. Not differentiable:
        an input that requires grad, a dual tensor or a ``torch.func`` transform raises."""
        names = self.result_names
        if not isinstance(out, (tuple, list)) or len(out) != len(names):
            raise TypeError(
                f"{self.name}: out must be a tuple of {len(names)} tensors ({', '.join(names)}), got {_describe(out)}"
            )
        if _cpp.needs_torch_formula(inputs):
            raise RuntimeError(
                f"{self.name}: out= results are not differentiable, but an input requires grad, is a dual "
                "tensor or is inside a torch.func transform (call it under torch.no_grad(), or without out=)"
            )
        like = inputs[0]
        written: list[torch.Tensor] = []
        for name, result, tail in zip(names, out, self.result_tails(sizes), strict=True):
            _check_out(self.name, name, result, (*batch, *tail), like, (*inputs, *written))
            written.append(result)
        if self.runs_on_cpp(inputs):
            _cpp.raw(f"{self.name}_jacobians_out")(*inputs, **dict(zip(names, out, strict=True)))
        else:
            for result, value in zip(out, self._shaped(self.jacobians(*inputs), batch, sizes), strict=True):
                result.copy_(value)
        return tuple(out)

    def torch_jacobians(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The torch-path ``(value, J_1, ..., J_k)``, shaped as the C++ kernel returns them."""
        batch, sizes = self.validate(inputs)
        return self._shaped(self.jacobians(*inputs), batch, sizes)

    def _shaped(
        self, results: tuple[torch.Tensor, ...], batch: torch.Size, sizes: Mapping[str, int]
    ) -> tuple[torch.Tensor, ...]:
        out = []
        for result, tail in zip(results, self.result_tails(sizes), strict=True):
            full = result.expand((*batch, *tail))
            out.append(full if full.is_contiguous() else full.contiguous())
        return tuple(out)

    def _jvp_from_jacobians(self, tangents: Sequence[torch.Tensor | None], *inputs: torch.Tensor) -> torch.Tensor:
        return self.jvp_of(self.jacobians(*inputs)[1:], tangents, inputs)

    def jvp_of(
        self,
        jacs: Sequence[torch.Tensor],
        tangents: Sequence[torch.Tensor | None],
        inputs: Sequence[torch.Tensor],
        under_vmaps_only: bool = False,
    ) -> torch.Tensor:
        """The JVP ``sum_i J_i t_i`` from the Jacobians ``jacs`` (the explicit Jacobians' layout);
        ``under_vmaps_only``: nothing differentiates it in forward mode (the C++ kernel JVP), so a
        vmapped tangent may meet J in one batched matmul (``contract_batched``)."""
        if self.elementwise:
            terms = [j * t for j, t in zip(jacs, tangents, strict=True) if t is not None]
            return sum(terms[1:], terms[0])
        contract = contract_batched if under_vmaps_only else contract_plain
        flat = jvp_from_jacobians(jacs, tangents, self.tail_dims, contract)
        return flat.reshape((*flat.shape[:-1], *self.out_tail(_sizes_of(self, inputs))))

    def __repr__(self) -> str:
        return f"Op({self.name!r})"


def _describe(x: object) -> str:
    if isinstance(x, (tuple, list)):
        return f"a {type(x).__name__} of {len(x)}"
    return type(x).__name__


def _check_out(
    fn: str, name: str, out: object, shape: tuple[int, ...], like: torch.Tensor, others: Sequence[torch.Tensor]
) -> None:
    """One ``out=`` tensor: exactly what the kernel would allocate, sharing memory with nothing."""
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"{fn}: out {name!r} must be a tensor, got {type(out).__name__}")
    if out.dtype != like.dtype:
        raise TypeError(f"{fn}: out {name!r} must have dtype {like.dtype} (the inputs'), got {out.dtype}")
    if tuple(out.shape) != shape:
        raise ValueError(f"{fn}: out {name!r} must have shape {tuple(shape)}, got {tuple(out.shape)}")
    if out.device != like.device:
        raise ValueError(f"{fn}: out {name!r} must be on {like.device} (the inputs' device), got {out.device}")
    if not out.is_contiguous():
        raise ValueError(f"{fn}: out {name!r} must be contiguous")
    if out.requires_grad and torch.is_grad_enabled():
        raise RuntimeError(f"{fn}: out {name!r} requires grad; out= results are not differentiable")
    for other in others:
        if _overlap(out, other):
            raise ValueError(f"{fn}: out {name!r} shares memory with an input or another result")


def _overlap(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether the byte ranges the two tensors span intersect (exact for contiguous ones)."""

    def span(t: torch.Tensor) -> tuple[int, int]:
        low = sum(min(0, (n - 1) * s) for n, s in zip(t.shape, t.stride(), strict=True))
        high = sum(max(0, (n - 1) * s) for n, s in zip(t.shape, t.stride(), strict=True))
        return t.data_ptr() + low * t.element_size(), t.data_ptr() + (high + 1) * t.element_size()

    if a.numel() == 0 or b.numel() == 0 or a.device != b.device:
        return False
    (a0, a1), (b0, b1) = span(a), span(b)
    return a0 < b1 and b0 < a1


class _AnySizes(dict):
    """Sizes for probing the rank of a computed output shape: every symbol has size 2."""

    def __missing__(self, key: str) -> int:
        return 2


def _sizes_of(op: Op, inputs: Sequence[torch.Tensor]) -> dict[str, int]:
    sizes: dict[str, int] = {}
    for arg, x in zip(op.args, inputs, strict=True):
        for d, s in zip(arg.tail, x.shape[x.dim() - len(arg.tail) :], strict=True):
            if isinstance(d, str):
                sizes[d] = s
    return sizes


def registry() -> tuple[Op, ...]:
    """Every declared op, in declaration order."""
    return tuple(REGISTRY.values())


def unregister(name: str) -> None:
    """Forget op ``name`` (tests that declare a temporary op)."""
    REGISTRY.pop(name, None)


def sample_inputs(
    op: Op, batches: tuple[int, ...] | Sequence[tuple[int, ...]], dtype: torch.dtype, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    """``op.sample`` inputs in ``dtype``: one batch shape for every argument, or one per argument.

    Drawn in float64 and then cast, so a float32 and a float64 call of one seed see the same
    numbers up to the cast.
    """
    per_arg: list[tuple[int, ...]]
    if not batches or isinstance(batches[0], int):
        per_arg = [tuple(batches)] * len(op.args)  # type: ignore[arg-type]
    else:
        per_arg = [tuple(b) for b in batches]  # type: ignore[arg-type]
    gen = torch.Generator().manual_seed(seed)
    return tuple(x.to(dtype) for x in op.sample(gen, per_arg))


__all__ = ["REGISTRY", "Arg", "Edge", "Op", "registry", "sample_inputs", "unregister"]


def _distinct(inputs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """The inputs, a tensor passed twice (``rotate_angle_axis(x, x)``) the second time as a view of
    itself: Dynamo cannot trace an autograd.Function given one tensor for two inputs, and through a
    view the gradient of both uses still reaches the tensor."""
    kept: list[torch.Tensor] = []
    for x in inputs:
        kept.append(x.view_as(x) if any(x is y for y in kept) else x)
    return tuple(kept)
