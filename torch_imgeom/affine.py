"""Section 4 of the seed: v' = A v + t."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ._checks import Arg
from ._linalg import eye_like, kron_identity, matvec, outer, rmatvec
from ._op import Edge, Op


def affine_value(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A v + t."""
    return matvec(A, v) + t


def _affine_jacobians(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, ...]:
    value = affine_value(A, t, v)
    batch = value.shape[:-1]
    m = A.shape[-2]
    # dv'/da = I (x) v^T with a = vec(A^T) (eq. 12): row i holds v in columns i*n .. i*n+n-1,
    # and exact zeros elsewhere (structural: 0 even where v is not finite).
    jac_A = kron_identity(v.expand(*batch, v.shape[-1]), m)
    # J_v = A, a fresh copy: the caller may write into it.
    return value, jac_A, eye_like(v, m, batch), A.expand(*batch, *A.shape[-2:]).clone()


def _affine_vjp(
    grad: torch.Tensor, needs: Sequence[bool], A: torch.Tensor, _t: torch.Tensor, v: torch.Tensor
) -> tuple[torch.Tensor | None, ...]:
    grad_A = outer(grad, v) if needs[0] else None
    grad_v = rmatvec(A, grad) if needs[2] else None
    return grad_A, grad, grad_v


def _affine_jvp(
    tangents: Sequence[torch.Tensor | None], A: torch.Tensor, _t: torch.Tensor, v: torch.Tensor
) -> torch.Tensor:
    tA, tt, tv = tangents
    out = None
    for term in (matvec(tA, v) if tA is not None else None, tt, matvec(A, tv) if tv is not None else None):
        if term is not None:
            out = term if out is None else out + term
    if out is None:
        raise RuntimeError("jvp called without any tangent")
    return out


def _reference_affine(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (A * v.unsqueeze(-2)).sum(-1) + t


def _sample_affine(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    def n(*shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=gen, dtype=torch.float64)

    return n(*b[0], 2, 3), n(*b[1], 2), n(*b[2], 3)


def _edges_affine() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(4)

    def n(*shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=gen, dtype=torch.float64).float().double()

    return (Edge("2x3", (n(4, 2, 3), n(4, 2), n(4, 3))), Edge("4x4", (n(3, 4, 4), n(3, 4), n(3, 4))))


def _kornia_affine(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> torch.Tensor | None:
    if A.shape[-2:] != (3, 3):
        return None
    import kornia.geometry as kg

    batch = torch.broadcast_shapes(A.shape[:-2], t.shape[:-1], v.shape[:-1])
    pose = torch.eye(4, dtype=A.dtype).repeat(*batch, 1, 1)
    pose[..., :3, :3] = A.expand(*batch, 3, 3)
    pose[..., :3, 3] = t.expand(*batch, 3)
    return kg.linalg.transform_points(pose.reshape(-1, 4, 4), v.expand(*batch, 3).reshape(-1, 1, 3)).reshape(*batch, 3)


AFFINE_TRANSFORM = Op(
    name="affine_transform",
    args=(Arg("A", ("m", "n")), Arg("t", ("m",)), Arg("v", ("n",))),
    out=("m",),
    value=affine_value,
    vjp=_affine_vjp,
    jvp=_affine_jvp,
    jacobians=_affine_jacobians,
    reference=_reference_affine,
    sample=_sample_affine,
    edges=_edges_affine(),
    kornia=_kornia_affine,
    cpp=True,
    jacobians_doc="""Affine map ``A v + t`` and its Jacobians (eqs. 11-13).

    Args:
        A: shape ``(*, m, n)``.
        t: shape ``(*, m)``.
        v: shape ``(*, n)``.

    Returns:
        ``(v', J_A, J_t, J_v)``: ``J_A = I (x) v^T`` of shape ``(*, m, m*n)`` against ``A``
        row by row, ``J_t = I`` of shape ``(*, m, m)``, ``J_v = A`` of shape ``(*, m, n)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> _, J_A, _, _ = jacobians.affine_transform(torch.eye(2), torch.zeros(2), torch.tensor([1.0, 2.0]))
        >>> J_A
        tensor([[1., 2., 0., 0.],
                [0., 0., 1., 2.]])
    """,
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
    return AFFINE_TRANSFORM(A, t, v)
