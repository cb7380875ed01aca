"""Section 5 of the seed: the Euclidean norm of a vector."""

from __future__ import annotations

import torch

from . import _dispatch
from ._function import jvp_from_jacobians
from ._registry import Op, register


def _unit_or_zero(v: torch.Tensor, norm: torch.Tensor) -> torch.Tensor:
    # d||v||/dv = v^T / ||v|| (eq. 14) has no limit at 0; use the zero subgradient there.
    nonzero = norm > 0
    return torch.where(nonzero, v / torch.where(nonzero, norm, torch.ones_like(norm)), torch.zeros_like(v))


def _norm_value(v: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(v, dim=-1)


def _norm_jacobians(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    norm = _norm_value(v)
    return norm, _unit_or_zero(v, norm.unsqueeze(-1)).unsqueeze(-2)


def _norm_vjp(grad: torch.Tensor, needs: tuple[bool, ...], v: torch.Tensor) -> tuple[torch.Tensor]:
    norm = _norm_value(v).unsqueeze(-1)
    return (grad.unsqueeze(-1) * _unit_or_zero(v, norm),)


def _norm_jvp(tangents: tuple[torch.Tensor | None, ...], v: torch.Tensor) -> torch.Tensor:
    _, jac = _norm_jacobians(v)
    return jvp_from_jacobians([jac], tangents, [1]).squeeze(-1)


register(
    Op(
        name="vector_norm",
        args=(("v", (None,)),),
        value=_norm_value,
        vjp=_norm_vjp,
        jvp=_norm_jvp,
        jacobians=_norm_jacobians,
        value_dims=0,
    )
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
    return _dispatch.apply("vector_norm", v)
