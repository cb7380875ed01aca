"""Small batched helpers used by the analytic formulas."""

from __future__ import annotations

import torch


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched inner product over the last dim, keeping it (``(*, 1)``)."""
    return (a * b).sum(dim=-1, keepdim=True)


def squared_norm(x: torch.Tensor) -> torch.Tensor:
    """Sum of squares over the last dim, ``(*, n) -> (*)``. A trailing dim of 2 (pixel
    residuals) as ``x0 x0 + x1 x1``: the same bits as ``(x * x).sum(-1)`` (one rounding either
    way), and 6.5x faster, since torch reduces a trailing dim of 2 slowly (31,843 residuals:
    0.16 against 1.05 ms, 1 thread)."""
    if x.shape[-1] == 2:
        a, b = x[..., 0], x[..., 1]
        return a * a + b * b
    return (x * x).sum(-1)


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched cross product of 3-vectors, broadcasting.

    ``expand`` rather than ``torch.broadcast_tensors``: the latter has no batching rule in
    the legacy vmap behind ``autograd.grad(is_grads_batched=True)`` and
    ``autograd.functional.jacobian(vectorize=True)``.
    """
    shape = torch.broadcast_shapes(a.shape, b.shape)
    a, b = a.expand(shape), b.expand(shape)
    return torch.linalg.cross(a, b, dim=-1)


def skew(v: torch.Tensor) -> torch.Tensor:
    """[v]_x, the (*, 3, 3) matrix with [v]_x u = v x u."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).unflatten(-1, (3, 3))


def vee_antisymmetric(m: torch.Tensor) -> torch.Tensor:
    """The 3-vector e with <M, [u]_x> = e . u for every u (Frobenius inner product)."""
    return torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], dim=-1)


def matvec(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched M v with broadcasting of the batch dims."""
    return (m @ v.unsqueeze(-1)).squeeze(-1)


def rmatvec(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched M^T v with broadcasting of the batch dims."""
    return (v.unsqueeze(-2) @ m).squeeze(-2)


def outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched a b^T."""
    return a.unsqueeze(-1) * b.unsqueeze(-2)


def eye_like(x: torch.Tensor, n: int, batch: torch.Size | tuple[int, ...]) -> torch.Tensor:
    """An (batch, n, n) identity with x's dtype and device."""
    return torch.eye(n, dtype=x.dtype, device=x.device).expand(*batch, n, n)


def kron_identity(v: torch.Tensor, m: int) -> torch.Tensor:
    """``I_m (x) v^T``, shape ``(*, m, m*k)`` for ``v`` of shape ``(*, k)``.

    Row i holds ``v`` in columns i*k .. i*k+k-1. The zeros are written, never computed as
    0 * v, so they stay exactly 0 where ``v`` is not finite (structural zeros).
    """
    if m == 0:
        return v.new_zeros((*v.shape[:-1], 0, 0))
    zeros = torch.zeros_like(v)
    return torch.stack([torch.cat([zeros] * i + [v] + [zeros] * (m - 1 - i), dim=-1) for i in range(m)], dim=-2)


def sum_to(grad: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor | None:
    """Reduce a gradient computed at the broadcast shape back to its input's shape."""
    if grad is None or grad.shape == like.shape:
        return grad
    return grad.sum_to_size(like.shape)
