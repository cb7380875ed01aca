"""Section 5 of the seed: the Euclidean norm of a vector."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ._checks import Arg
from ._op import Edge, Op


def _unit_or_zero(v: torch.Tensor, norm: torch.Tensor) -> torch.Tensor:
    # d||v||/dv = v^T / ||v|| (eq. 14) has no limit at 0; use the zero subgradient there.
    nonzero = norm > 0
    return torch.where(nonzero, v / torch.where(nonzero, norm, torch.ones_like(norm)), torch.zeros_like(v))


def _power_of_two_scale(v: torch.Tensor) -> torch.Tensor:
    """2^k with max |v_i| / 2^k in [1, 2), ``(*, 1)``; 1 where v is 0 or not finite.

    Dividing by it is exact, and the squares of the scaled entries neither overflow nor
    underflow: ``torch.linalg.vector_norm`` of (3e30, 4e30) in float32 is inf, this is 5e30.
    """
    largest = v.detach().abs().amax(dim=-1, keepdim=True) if v.shape[-1] else v.new_zeros((*v.shape[:-1], 1))
    scale = torch.exp2(torch.floor(torch.log2(largest)))
    return torch.where((largest > 0) & torch.isfinite(largest), scale, torch.ones_like(scale))


def norm_value(v: torch.Tensor) -> torch.Tensor:
    """||v|| over the last dim, without overflow or underflow of the squares."""
    scale = _power_of_two_scale(v)
    return (scale * torch.linalg.vector_norm(v / scale, dim=-1, keepdim=True)).squeeze(-1)


def _norm_jacobians(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    norm = norm_value(v)
    return norm, _unit_or_zero(v, norm.unsqueeze(-1)).unsqueeze(-2)


def _norm_vjp(grad: torch.Tensor, _needs: Sequence[bool], v: torch.Tensor) -> tuple[torch.Tensor]:
    norm = norm_value(v).unsqueeze(-1)
    return (grad.unsqueeze(-1) * _unit_or_zero(v, norm),)


def _norm_jvp(tangents: Sequence[torch.Tensor | None], v: torch.Tensor) -> torch.Tensor:
    norm = norm_value(v).unsqueeze(-1)
    return (_unit_or_zero(v, norm) * tangents[0]).sum(-1)  # type: ignore[operator]


def _reference_norm(v: torch.Tensor) -> torch.Tensor:
    return torch.sqrt((v * v).sum(-1))


def _sample_norm(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    v = torch.randn((*b[0], 5), generator=gen, dtype=torch.float64)
    return (v + 0.5 * torch.where(v < 0, -1.0, 1.0),)  # no entry near 0, so ||v|| > 0


def _edges_norm() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(5)
    v = torch.randn(5, 3, generator=gen, dtype=torch.float64).float().double()
    # At 0 the norm is not differentiable: only the zero subgradient is checked (no 2nd order).
    zero = torch.zeros(2, 3, dtype=torch.float64)
    return (Edge("random", (v,)), Edge("zero vector", (zero,), second_order=False, differentiable=False))


VECTOR_NORM = Op(
    name="vector_norm",
    args=(Arg("v", ("n",)),),
    out=(),
    value=norm_value,
    vjp=_norm_vjp,
    jvp=_norm_jvp,
    jacobians=_norm_jacobians,
    reference=_reference_norm,
    sample=_sample_norm,
    edges=_edges_norm(),
    cpp=True,
    jacobians_doc="""Norm and its Jacobian ``v^T / ||v||`` (eq. 14; zero at ``v = 0``).

    Args:
        v: shape ``(*, n)``.

    Returns:
        ``(||v||, J)``: norms of shape ``(*)``, ``J`` of shape ``(*, 1, n)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> jacobians.vector_norm(torch.tensor([3.0, 4.0]))
        (tensor(5.), tensor([[0.6000, 0.8000]]))
    """,
)


def vector_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm ``||v||`` over the last dimension (seed section 5).

    Args:
        v: vectors, shape ``(*, n)``.

    Returns:
        Norms, shape ``(*)``.

    Jacobian:
        ``torch_imgeom.jacobians.vector_norm(v)`` returns ``(norm, J)`` with ``J`` of shape
        ``(*, 1, n)``, ``J = v^T / ||v||`` (eq. 14), and the zero subgradient at ``v = 0``.

    Example:
        >>> import torch, torch_imgeom
        >>> torch_imgeom.vector_norm(torch.tensor([3.0, 4.0]))
        tensor(5.)
    """
    return VECTOR_NORM(v)
