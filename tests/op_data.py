"""The ops under test, derived from the op registry (``torch_imgeom._op``), and helpers shared
by the test_ops_* and test_cpp_* files. A data module: no tests here.

Every op declared anywhere (including the torch-only op that ``tests/conftest.py`` declares to
prove the point) is in ``CASES``, so an op added to the library is tested by every
parametrized test without new test code.

Inputs are drawn in float64 and then cast, so that a float32 and a float64 test of one seed
see the same numbers (up to the cast); references are evaluated in float64 on the (possibly
float32-rounded) inputs themselves.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch.func import jacrev, vmap

import torch_imgeom
from torch_imgeom import jacobians
from torch_imgeom._op import Op, registry, sample_inputs

Batch = tuple[int, ...]
Shape = tuple[int, ...]
F64 = torch.float64


@dataclass(frozen=True)
class OpCase:
    """One op and what the tests need to know about it (all of it from its ``Op``)."""

    op: Op

    @property
    def name(self) -> str:
        return self.op.name

    @property
    def fn(self) -> Callable[..., torch.Tensor]:
        """The public function (the op itself for an op declared by a test)."""
        return getattr(torch_imgeom, self.name, self.op)

    @property
    def jac(self) -> Callable[..., tuple[torch.Tensor, ...]]:
        return getattr(jacobians, self.name, self.op.explicit_jacobians)

    @property
    def ref(self) -> Callable[..., torch.Tensor]:
        return self.op.reference

    @property
    def tails(self) -> tuple[Shape, ...]:
        """Trailing shapes of the sampled inputs."""
        xs = sample_inputs(self.op, (), F64)
        return tuple(tuple(x.shape[x.dim() - len(a.tail) :]) for x, a in zip(xs, self.op.args, strict=True))

    @property
    def out_tail(self) -> Shape:
        _, sizes = self.op.validate(sample_inputs(self.op, (), F64))
        return self.op.out_tail(sizes)

    @property
    def arity(self) -> int:
        return len(self.op.args)

    @property
    def arg_names(self) -> list[str]:
        return [a.name for a in self.op.args]

    @property
    def k32(self) -> float:
        return self.op.k32

    @property
    def k64(self) -> float:
        return self.op.k64

    @property
    def elementwise(self) -> bool:
        return self.op.elementwise

    @property
    def out_dim(self) -> int:
        return math.prod(self.out_tail)

    def in_dim(self, i: int) -> int:
        return math.prod(self.tails[i])

    @property
    def broadcasts(self) -> tuple[tuple[Batch, ...], ...]:
        """Broadcasting patterns of the per-argument batch shapes (multi-input ops)."""
        k = self.arity
        if k == 1:
            return ()
        return (
            ((2, 1), *[(2, 5)] * (k - 1)),
            ((), *[(6,)] * (k - 1)),
            (*[(4,)] * (k - 1), ()),
            tuple((3, 1) if i % 2 == 0 else (1, 2) for i in range(k)),
        )

    def __repr__(self) -> str:
        return self.name


def cases() -> list[OpCase]:
    """Every declared op (read at collection time, after conftest's test op is declared)."""
    return [OpCase(op) for op in registry()]


CASES = cases()
CASES_BY_NAME = {c.name: c for c in CASES}
MULTI_INPUT = [c for c in CASES if c.arity > 1]
CPP_CASES = [c for c in CASES if c.op.cpp]


def sample(
    case: OpCase, batches: Batch | Sequence[Batch], dtype: torch.dtype, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    """Inputs for ``case``: one batch shape for every argument, or one per argument."""
    return sample_inputs(case.op, batches, dtype, seed)


def batch_of(case: OpCase, inputs: Sequence[torch.Tensor]) -> torch.Size:
    return torch.broadcast_shapes(*(x.shape[: x.dim() - len(t)] for x, t in zip(inputs, case.tails, strict=True)))


def expand_inputs(case: OpCase, inputs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    batch = batch_of(case, inputs)
    return tuple(x.expand((*batch, *t)) for x, t in zip(inputs, case.tails, strict=True))


def reference_jacobians(case: OpCase, inputs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """``torch.func.jacrev`` of the plain-autograd reference, in float64, over the batch.

    Returns ``(value, J_1, ..., J_k)`` shaped like ``torch_imgeom.jacobians`` (the
    derivative with x's shape for an elementwise op).
    """
    inputs = tuple(x.detach().to(F64) for x in inputs)
    batch = batch_of(case, inputs)
    flat = tuple(x.reshape(-1, *t) for x, t in zip(expand_inputs(case, inputs), case.tails, strict=True))
    argnums = tuple(range(case.arity))
    jacs = vmap(jacrev(case.ref, argnums=argnums))(*flat)
    value = case.ref(*inputs).expand((*batch, *case.out_tail))
    if case.elementwise:
        return value, jacs[0].reshape(batch)
    return value, *(j.reshape(*batch, case.out_dim, case.in_dim(i)) for i, j in enumerate(jacs))


def reference_grads(case: OpCase, inputs: Sequence[torch.Tensor], grad_out: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Plain autograd of the reference (float64) for the vector-Jacobian product."""
    xs = tuple(x.detach().to(F64).requires_grad_(True) for x in inputs)
    out = case.ref(*xs)
    return torch.autograd.grad(out, xs, grad_out.to(F64))


def eps(dtype: torch.dtype) -> float:
    return torch.finfo(dtype).eps


def assert_close_scaled(
    actual: torch.Tensor, expected: torch.Tensor, tol: float | torch.Tensor, what: str = ""
) -> float:
    """|actual - expected| <= tol * (1 + |expected|) elementwise; returns the worst ratio.

    ``expected`` is float64; the ratio is the error in units of ``tol * (1 + |expected|)``.
    ``tol`` may be a tensor broadcasting against ``expected`` (a per-sample condition).
    """
    assert actual.shape == expected.shape, f"{what}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    if actual.numel() == 0:
        return 0.0
    diff = (actual.to(F64) - expected.to(F64)).abs()
    assert not torch.isnan(diff).any(), f"{what}: nan where the expected value is {expected[torch.isnan(diff)]}"
    bound = tol * (1.0 + expected.to(F64).abs())
    ratio = (diff / bound).max().item()
    shown = f"{tol:.3g}" if isinstance(tol, float) else "tol"
    assert ratio <= 1.0, f"{what}: worst error is {ratio:.3g} x the tolerance {shown} * (1 + |expected|)"
    return ratio


# --- C++-vs-torch helpers -----------------------------------------------------------------


def make_inputs(case: OpCase, batches: Sequence[Shape], dtype: torch.dtype, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Sampled inputs; angle-axis arguments scaled so that both series branches run."""
    xs = list(sample(case, batches, F64, seed))
    for i, arg in enumerate(case.op.args):
        if arg.name == "omega" and xs[i].dim() >= 2 and xs[i].shape[0] > 0:
            scale = torch.ones((*xs[i].shape[:-1], 1), dtype=F64)
            flat = scale.view(-1)
            flat[0::3] = 1e-4
            flat[1::3] = 0.3
            xs[i] = xs[i] * scale
    return tuple(x.to(dtype) for x in xs)


def batch_patterns(case: OpCase) -> dict[str, list[Shape]]:
    """Per-argument batch shapes: same batch, broadcast, shared first argument, empty."""
    k = case.arity
    patterns: dict[str, list[Shape]] = {
        "scalar": [()] * k,
        "batch7": [(7,)] * k,
        "batch3x4x5": [(3, 4, 5)] * k,
        "empty": [(0,)] * k,
    }
    if k > 1:
        patterns["shared_first"] = [(), *[(6,)] * (k - 1)]
        patterns["partial_broadcast"] = [(3, 1), *[(1, 4)] * (k - 1)]
        patterns["empty_shared"] = [(), *[(0,)] * (k - 1)]
    return patterns


def non_contiguous(x: torch.Tensor) -> torch.Tensor:
    """The same values with stride 2 in every dim."""
    y = torch.empty((*x.shape, 2), dtype=x.dtype).select(-1, 0)
    y.copy_(x)
    assert not y.is_contiguous() or y.numel() <= 1
    return y


class _References:
    """``REF.<op name>`` is the op's independent reference; ``REF.skew`` & co. its building blocks."""

    def __getattr__(self, name: str) -> Callable[..., torch.Tensor]:
        from torch_imgeom import _reference
        from torch_imgeom._op import REGISTRY

        if name in REGISTRY:
            return REGISTRY[name].reference
        return getattr(_reference, name)


REF = _References()
