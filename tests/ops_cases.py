"""The table of core ops for the tests: public function, Jacobian function, reference and
a sampler of well-conditioned random inputs, plus helpers shared by the test_ops_* files.

Inputs are always drawn in float64 and then cast, so that a float32 test and a float64
test of the same seed see the same numbers (up to the cast); references are always
evaluated in float64 on the (possibly float32-rounded) inputs themselves.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch.func import jacrev, vmap

import torch_imgeom
from torch_imgeom import _reference, jacobians

Batch = tuple[int, ...]
F64 = torch.float64


def _u(gen: torch.Generator, shape: Sequence[int], lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(tuple(shape), generator=gen, dtype=F64)


def _n(gen: torch.Generator, shape: Sequence[int]) -> torch.Tensor:
    return torch.randn(tuple(shape), generator=gen, dtype=F64)


# --- samplers: (generator, per-argument batch shapes) -> float64 inputs ---------------


def _sample_sinc(gen, b):
    return (_u(gen, b[0], -6.0, 6.0),)


def _sample_parameterize(gen, b):
    # Nonzero vectors of any scale; a kept away from 0, where the sign flip makes the map
    # jump between antipodes (tested on its own in test_ops_semantics).
    v = _n(gen, (*b[0], 4))
    a = torch.where(_n(gen, b[0]) < 0, -1.0, 1.0) * _u(gen, b[0], 0.3, 2.0)
    scale = _u(gen, (*b[0], 1), 0.5, 3.0)
    return (scale * torch.cat([a.unsqueeze(-1), v[..., 1:]], dim=-1),)


def _sample_deparameterize(gen, b):
    return (_n(gen, (*b[0], 3)) * _u(gen, (*b[0], 1), 0.2, 2.5),)


def _sample_normalize(gen, b):
    # Norms in (0.2, 12), away (by >= 0.1) from the jumps of the wrap at (2k + 1) pi.
    direction = _n(gen, (*b[0], 3))
    direction = direction / torch.linalg.vector_norm(direction, dim=-1, keepdim=True)
    turns = torch.randint(0, 2, b[0], generator=gen).to(F64)
    offset = _u(gen, b[0], 0.2, 2 * math.pi - 0.3)
    offset = torch.where(offset > math.pi - 0.1, offset + 0.2, offset)  # skip (pi - 0.1, pi + 0.1)
    norm = 2 * math.pi * turns + offset
    return (norm.unsqueeze(-1) * direction,)


def _sample_project_points(gen, b):
    P = torch.eye(3, 4, dtype=F64) + 0.1 * _n(gen, (*b[0], 3, 4))
    X = torch.cat([_n(gen, (*b[1], 2)), _u(gen, (*b[1], 1), 2.5, 4.0), _u(gen, (*b[1], 1), 0.8, 1.2)], dim=-1)
    return P, X


def _sample_apply_homography(gen, b):
    H = torch.eye(3, dtype=F64) + 0.05 * _n(gen, (*b[0], 3, 3))
    x = torch.cat([_u(gen, (*b[1], 2), -1.0, 1.0), _u(gen, (*b[1], 1), 0.8, 1.2)], dim=-1)
    return H, x


def _sample_project_points_normalized(gen, b):
    omega = 0.7 * _n(gen, (*b[0], 3))
    t = torch.cat([0.1 * _n(gen, (*b[1], 2)), _u(gen, (*b[1], 1), 3.5, 4.5)], dim=-1)
    X = _u(gen, (*b[2], 3), -1.0, 1.0)
    return omega, t, X


def _sample_affine(gen, b):
    return _n(gen, (*b[0], 2, 3)), _n(gen, (*b[1], 2)), _n(gen, (*b[2], 3))


def _sample_vector_norm(gen, b):
    v = _n(gen, (*b[0], 5))
    return (v + 0.5 * torch.where(v < 0, -1.0, 1.0),)  # no entry near 0, so ||v|| > 0


def _sample_rotate(gen, b):
    return _n(gen, (*b[0], 3)), _n(gen, (*b[1], 3))


def _sample_rotation_matrix(gen, b):
    return (_n(gen, (*b[0], 3)),)


@dataclass(frozen=True)
class OpCase:
    """One op and what the tests need to know about it."""

    name: str
    tails: tuple[tuple[int, ...], ...]
    out_tail: tuple[int, ...]
    sampler: Callable[[torch.Generator, Sequence[Batch]], tuple[torch.Tensor, ...]]
    #: condition factor: float32 results stay within k * eps32 * (1 + |ref|) of float64.
    k32: float = 16.0
    elementwise: bool = False
    #: extra broadcasting cases: per-argument batch shapes.
    broadcasts: tuple[tuple[Batch, ...], ...] = field(default_factory=tuple)

    @property
    def fn(self) -> Callable[..., torch.Tensor]:
        return getattr(torch_imgeom, self.name)

    @property
    def jac(self) -> Callable[..., tuple[torch.Tensor, ...]]:
        return getattr(jacobians, self.name)

    @property
    def ref(self) -> Callable[..., torch.Tensor]:
        return _reference.REFERENCES[self.name]

    @property
    def arity(self) -> int:
        return len(self.tails)

    @property
    def out_dim(self) -> int:
        return math.prod(self.out_tail)

    def in_dim(self, i: int) -> int:
        return math.prod(self.tails[i])

    def __repr__(self) -> str:
        return self.name


CASES = [
    OpCase("sinc", ((),), (), _sample_sinc, elementwise=True),
    OpCase("parameterize_homogeneous", ((4,),), (3,), _sample_parameterize),
    OpCase("deparameterize_homogeneous", ((3,),), (4,), _sample_deparameterize),
    OpCase("normalize_homogeneous_parameter", ((3,),), (3,), _sample_normalize, k32=64.0),
    OpCase(
        "project_points",
        ((3, 4), (4,)),
        (2,),
        _sample_project_points,
        broadcasts=(((2, 1), (2, 5)), ((), (6,)), ((3,), ()), ((4, 1), (1, 3))),
    ),
    OpCase(
        "apply_homography",
        ((3, 3), (3,)),
        (2,),
        _sample_apply_homography,
        broadcasts=(((2, 1), (2, 5)), ((), (6,)), ((3,), ()), ((4, 1), (1, 3))),
    ),
    OpCase(
        "project_points_normalized",
        ((3,), (3,), (3,)),
        (2,),
        _sample_project_points_normalized,
        broadcasts=(((2, 1), (2, 1), (2, 5)), ((), (), (6,)), ((4,), (1,), ()), ((3, 1), (1, 2), (3, 2))),
    ),
    OpCase(
        "affine_transform",
        ((2, 3), (2,), (3,)),
        (2,),
        _sample_affine,
        broadcasts=(((2, 1), (2, 1), (2, 5)), ((), (), (6,)), ((), (4,), ()), ((3, 1), (1, 2), (2,))),
    ),
    OpCase("vector_norm", ((5,),), (), _sample_vector_norm),
    OpCase(
        "rotate_angle_axis",
        ((3,), (3,)),
        (3,),
        _sample_rotate,
        broadcasts=(((), (6,)), ((2, 1), (2, 5)), ((4,), ()), ((3, 1), (1, 2))),
    ),
    OpCase("angle_axis_to_rotation_matrix", ((3,),), (3, 3), _sample_rotation_matrix),
]
CASES_BY_NAME = {c.name: c for c in CASES}
MULTI_INPUT = [c for c in CASES if c.arity > 1]


def sample(
    case: OpCase, batches: Batch | Sequence[Batch], dtype: torch.dtype, seed: int = 0
) -> tuple[torch.Tensor, ...]:
    """Inputs for ``case``: one batch shape for every argument, or one per argument."""
    if not batches or isinstance(batches[0], int):
        batches = [tuple(batches)] * case.arity
    gen = torch.Generator().manual_seed(seed)
    return tuple(x.to(dtype) for x in case.sampler(gen, [tuple(b) for b in batches]))


def batch_of(case: OpCase, inputs: Sequence[torch.Tensor]) -> torch.Size:
    return torch.broadcast_shapes(*(x.shape[: x.dim() - len(t)] for x, t in zip(inputs, case.tails, strict=True)))


def expand_inputs(case: OpCase, inputs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    batch = batch_of(case, inputs)
    return tuple(x.expand((*batch, *t)) for x, t in zip(inputs, case.tails, strict=True))


def reference_jacobians(case: OpCase, inputs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """``torch.func.jacrev`` of the plain-autograd reference, in float64, over the batch.

    Returns ``(value, J_1, ..., J_k)`` shaped like ``torch_imgeom.jacobians`` (the
    derivative with x's shape for the elementwise sinc).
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
