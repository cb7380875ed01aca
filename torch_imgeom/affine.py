"""Section 4 of the seed: v' = A v + t."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from . import _dispatch
from ._linalg import eye_like, matvec, outer, rmatvec
from ._registry import Op, register


def _check_sizes(fn: str, inputs: Sequence[torch.Tensor]) -> None:
    A, t, v = inputs
    m, n = A.shape[-2:]
    if t.shape[-1] != m:
        raise ValueError(f"{fn}: argument 't' must have shape (*, {m}) to match A (*, {m}, {n}), got {tuple(t.shape)}")
    if v.shape[-1] != n:
        raise ValueError(f"{fn}: argument 'v' must have shape (*, {n}) to match A (*, {m}, {n}), got {tuple(v.shape)}")


def _affine_value(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return matvec(A, v) + t


def _affine_jacobians(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, ...]:
    value = _affine_value(A, t, v)
    batch = value.shape[:-1]
    m, n = A.shape[-2:]
    eye = eye_like(v, m, batch)
    # dv'/da = I (x) v^T with a = vec(A^T) (eq. 12): row i holds v in columns i*n .. i*n+n-1.
    jac_A = (eye.unsqueeze(-1) * v.unsqueeze(-2).unsqueeze(-2)).flatten(-2)
    return value, jac_A, eye, A.expand(*batch, m, n)


def _affine_vjp(
    grad: torch.Tensor, needs: tuple[bool, ...], A: torch.Tensor, t: torch.Tensor, v: torch.Tensor
) -> tuple[torch.Tensor | None, ...]:
    grad_A = outer(grad, v) if needs[0] else None
    grad_v = rmatvec(A, grad) if needs[2] else None
    return grad_A, grad, grad_v


def _affine_jvp(
    tangents: tuple[torch.Tensor | None, ...], A: torch.Tensor, t: torch.Tensor, v: torch.Tensor
) -> torch.Tensor:
    tA, tt, tv = tangents
    out = None
    for term in (matvec(tA, v) if tA is not None else None, tt, matvec(A, tv) if tv is not None else None):
        if term is not None:
            out = term if out is None else out + term
    return out


register(
    Op(
        name="affine_transform",
        args=(("A", (None, None)), ("t", (None,)), ("v", (None,))),
        shown={"A": ("m", "n"), "t": ("m",), "v": ("n",)},
        value=_affine_value,
        vjp=_affine_vjp,
        jvp=_affine_jvp,
        jacobians=_affine_jacobians,
        extra_check=_check_sizes,
    )
)


def affine_transform(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Affine map ``v' = A v + t`` (seed section 4, eq. 10).

    Args:
        A: linear part, shape ``(*, m, n)``.
        t: translation, shape ``(*, m)``.
        v: vectors, shape ``(*, n)``.

    Returns:
        ``A v + t``, shape ``(*, m)`` over the broadcast batch shape.

    Jacobian:
        ``torch_imgeom.jacobians.affine_transform(A, t, v)`` returns ``(v', J_A, J_t, J_v)``:
        ``J_A = I (x) v^T`` of shape ``(*, m, m*n)`` with ``A`` flattened row by row
        (``a = vec(A^T)``, eq. 12), ``J_t = I`` of shape ``(*, m, m)`` (eq. 13) and
        ``J_v = A`` of shape ``(*, m, n)`` (eq. 11).

    Example:
        >>> import torch, torch_imgeom
        >>> A = torch.tensor([[2.0, 0.0], [0.0, 3.0]])
        >>> torch_imgeom.affine_transform(A, torch.tensor([1.0, 1.0]), torch.tensor([1.0, 1.0]))
        tensor([3., 4.])
    """
    return _dispatch.apply("affine_transform", A, t, v)
