"""Homography refinement (seed sections 2 and 8) and the normalized DLT that starts it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import torch

from .. import jacobians
from .._checks import check_same_dtype_device, check_tensor
from ..homogeneous import deparameterize_homogeneous, normalize_homogeneous_parameter, parameterize_homogeneous
from ..lm import Loss, SolverOptions
from ..lm.implicit import CostModel, wants_gradient
from ..projection import apply_homography
from .minimizer import (
    BATCHED_OPTIONS,
    DroppedPoints,
    LMResult,
    _take,
    attach_gradient,
    check_solver_dtype,
    levenberg_marquardt,
)
from .pose import _check_correspondences, _rows_of_points


@dataclass
class HomographyResult(LMResult):
    """``LMResult`` of ``refine_homography`` (``x`` the 8 sphere parameters) with ``H (B, 3, 3)``.

    ``H`` has unit Frobenius norm (the deparameterized unit 9-vector, row by row).
    """

    H: torch.Tensor | None = None


def _hartley_normalization(points: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Similarities T (B, 3, 3) moving the kept points' centroid to 0 and mean distance to sqrt(2)."""
    total = weights.sum(-1, keepdim=True).clamp(min=1.0)
    centroid = (points * weights.unsqueeze(-1)).sum(1) / total
    distance = torch.linalg.vector_norm(points - centroid.unsqueeze(1), dim=-1)
    mean_distance = (distance * weights).sum(-1, keepdim=True) / total
    s = (2.0**0.5) / mean_distance
    T = torch.zeros(points.shape[0], 3, 3, dtype=points.dtype, device=points.device)
    T[:, 0, 0] = T[:, 1, 1] = s.squeeze(-1)
    T[:, :2, 2] = -s * centroid
    T[:, 2, 2] = 1.0
    return T


def homography_dlt(x1: torch.Tensor, x2: torch.Tensor, *, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Normalized direct linear transform: B homographies with ``x2 ~ H x1`` (Hartley & Zisserman 4.4).

    Each problem's points are moved to centroid 0 and mean distance sqrt(2); the two
    equations per correspondence of ``x2 x (H x1) = 0`` are stacked and ``H`` is the
    eigenvector of ``A^T A`` of least eigenvalue, then denormalized.

    Args:
        x1: source points (inhomogeneous), shape ``(B, N, 2)``, ``N >= 4`` kept.
        x2: target points, shape ``(B, N, 2)``.
        mask: boolean ``(B, N)``, false drops a correspondence.

    Returns:
        Homographies, shape ``(B, 3, 3)``, with unit Frobenius norm.

    Example:
        >>> import torch
        >>> from torch_imgeom.refine import homography_dlt
        >>> x1 = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]], dtype=torch.float64)
        >>> H = homography_dlt(x1, 2.0 * x1 + 1.0)
        >>> (H / H[:, 2:, 2:]).round(decimals=6) + 0.0  # + 0.0 turns -0. into 0.
        tensor([[[2., 0., 1.],
                 [0., 2., 1.],
                 [0., 0., 1.]]], dtype=torch.float64)
    """
    fn = "homography_dlt"
    B, N = _check_correspondences(fn, {"x1": (x1, 2), "x2": (x2, 2)}, mask)
    kept = N if mask is None else int(mask.sum(-1).min()) if B else N
    if kept < 4:
        raise ValueError(f"{fn}: a homography needs at least 4 correspondences per problem, got {kept}")
    w = torch.ones(B, N, dtype=x1.dtype, device=x1.device) if mask is None else mask.to(x1.dtype)
    T1, T2 = _hartley_normalization(x1, w), _hartley_normalization(x2, w)
    ones = torch.ones(B, N, 1, dtype=x1.dtype, device=x1.device)
    p = (T1.unsqueeze(1) @ torch.cat([x1, ones], -1).unsqueeze(-1)).squeeze(-1)
    q = (T2.unsqueeze(1) @ torch.cat([x2, ones], -1).unsqueeze(-1)).squeeze(-1)
    zeros = torch.zeros_like(p)
    u, v = q[..., :1] / q[..., 2:], q[..., 1:2] / q[..., 2:]
    # Rows of x2 x (H x1) = 0 against h = vec(H^T): [0, -p, v p] and [p, 0, -u p].
    rows = torch.stack([torch.cat([zeros, -p, v * p], -1), torch.cat([p, zeros, -u * p], -1)], dim=2)
    A = (rows * w[..., None, None]).flatten(1, 2)
    _, vectors = torch.linalg.eigh(A.transpose(-1, -2) @ A)
    H_normalized = vectors[..., 0].reshape(B, 3, 3)
    H = torch.linalg.solve(T2, H_normalized @ T1)
    return H / torch.linalg.matrix_norm(H, keepdim=True)


def refine_homography(
    H: torch.Tensor,
    x1: torch.Tensor,
    x2: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    loss: str = "trivial",
    loss_scale: float | torch.Tensor = 1.0,
    chunk_size: int | None = 512,
    options: SolverOptions | None = None,
    **overrides: Any,
) -> HomographyResult:
    """Refine B homographies by the transfer error ``|dehom(H x1_i) - x2_i|^2``.

    ``H``'s 9 entries (row by row) live on the unit sphere through the minimal
    parameterization of seed section 2: 8 parameters ``v``, ``h = deparameterize(v)``,
    wrapped by eq. 4 after every step (``update_fn``). The Jacobian chains
    ``jacobians.apply_homography`` (section 8) with ``jacobians.deparameterize_homogeneous``.

    Args:
        H: starting homographies, shape ``(B, 3, 3)``, any nonzero scale.
        x1: source points (inhomogeneous), shape ``(B, N, 2)``.
        x2: observed target points, shape ``(B, N, 2)``.
        mask: boolean ``(B, N)``, false drops a correspondence.
        weights: per-correspondence weights, shape ``(B, N)``.
        loss: ``"trivial"``, ``"huber"`` or ``"cauchy"`` on each correspondence's squared error.
        loss_scale: the loss's scale, in the units of ``x2``: a positive finite number or a
            0-dim tensor.
        chunk_size: problems evaluated per call (memory only).
        options: a ``torch_imgeom.lm.SolverOptions`` (Ceres's defaults when None).
        **overrides: ``SolverOptions`` fields overriding ``options``, as in ``levenberg_marquardt``.

    Gradients: ``x``, ``H`` and the costs are differentiable in ``x1``, ``x2``, ``weights`` and a
    tensor ``loss_scale``, by the implicit function theorem in the 8 sphere coordinates (the
    chain to ``H`` is autograd's); ``backward`` as in ``refine_pose``. The starting ``H`` gets a
    zero gradient. ``covariance()`` is that of the 8 coordinates.

    Returns:
        ``HomographyResult``: ``LMResult`` with ``x`` the parameters ``(B, 8)`` and ``H (B, 3, 3)``
        of unit Frobenius norm.

    Example:
        >>> import torch, torch_imgeom
        >>> from torch_imgeom.refine import refine_homography
        >>> x1 = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.2]]], dtype=torch.float64)
        >>> H_true = torch.tensor([[[1.0, 0.1, 0.2], [0.0, 1.2, -0.1], [0.05, 0.0, 1.0]]], dtype=torch.float64)
        >>> x2 = torch_imgeom.apply_homography(H_true[:, None], torch.cat([x1, torch.ones(1, 5, 1)], -1))
        >>> result = refine_homography(torch.eye(3, dtype=torch.float64)[None], x1, x2)
        >>> bool(torch.allclose(result.H / result.H[:, 2:, 2:], H_true, atol=1e-10))
        True
    """
    fn = "refine_homography"
    for name, value in (("H", H), ("x1", x1), ("x2", x2)):
        check_solver_dtype(fn, name, value)
    if H.dim() != 3 or H.shape[1:] != (3, 3):
        raise ValueError(f"{fn}: argument 'H' must have shape (B, 3, 3), got {tuple(H.shape)}")
    B, N = _check_correspondences(fn, {"x1": (x1, 2), "x2": (x2, 2)}, mask)
    if H.shape[0] != B:
        raise ValueError(f"{fn}: argument 'H' must have B = {B} rows like 'x1', got {tuple(H.shape)}")
    check_same_dtype_device(fn, {"H": H, "x1": x1})
    if weights is not None:
        check_tensor(fn, "weights", weights)
        if tuple(weights.shape) != (B, N):
            raise ValueError(f"{fn}: argument 'weights' must have shape ({B}, {N}), got {tuple(weights.shape)}")
    settings = SolverOptions.merged(fn, options, overrides, BATCHED_OPTIONS)
    robust, scale = Loss.from_arguments(fn, loss, loss_scale)
    robust.check_range(fn, x1.dtype)
    grad_wanted = wants_gradient(settings.backward, (H, x1, x2, weights, scale))
    unroll = grad_wanted and settings.backward == "unroll"
    keep = (
        None
        if weights is None and mask is None
        else (
            (weights if weights is not None else torch.ones(B, N, dtype=x1.dtype, device=x1.device))
            * (mask if mask is not None else 1.0)
        )
    )
    data = (x1, x2, keep) if unroll else (x1.detach(), x2.detach(), None if keep is None else keep.detach())
    v0 = parameterize_homogeneous((H if grad_wanted else H.detach()).reshape(B, 9))
    result = levenberg_marquardt(
        _homography_terms(*data[:2]),
        v0 if unroll else v0.detach(),
        params=[d for d in data[:2] if d.requires_grad],
        weights=_rows_of_points(data[2]),
        loss=robust.name,
        loss_scale=scale if unroll and scale is not None else robust.scale,
        residual_block_size=2,
        update_fn=lambda v, dv: normalize_homogeneous_parameter(v + dv),
        indexed=True,
        chunk_size=chunk_size,
        options=replace(settings, backward="unroll" if unroll else "none"),
    )
    if grad_wanted and not unroll:
        model = CostModel(
            _homography_residuals(x1, x2, keep),
            _rows_of_points(keep),
            robust,
            scale,
            2,
            tuple(d for d in (x1, x2, weights, scale) if d is not None),
        )
        attach_gradient(fn, result, model, v0, settings)
    return HomographyResult(**vars(result), H=deparameterize_homogeneous(result.x).reshape(B, 3, 3))


def _homogeneous(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, torch.ones_like(x[..., :1])], dim=-1)


def _homography_terms(
    x1: torch.Tensor, x2: torch.Tensor
) -> Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """Residuals (K, 2N) and their Jacobian (K, 2N, 8) in the sphere coordinates, for the solver."""
    B, x1_h = x1.shape[0], _homogeneous(x1)

    def terms(v: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, J_h = jacobians.deparameterize_homogeneous(v)
        mapped, J_H, _ = jacobians.apply_homography(h.reshape(-1, 1, 3, 3), _take(x1_h, index, B))
        return (mapped - _take(x2, index, B)).flatten(1), (J_H @ J_h.unsqueeze(1)).flatten(1, 2)

    return terms


def _homography_residuals(
    x1: torch.Tensor, x2: torch.Tensor, keep: torch.Tensor | None
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The residuals (K, 2N) differentiable in v, x1 and x2; a dropped correspondence is
    replaced as ``DroppedPoints`` says."""
    dropped = DroppedPoints(keep)

    def residuals(v: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        a, b = dropped.take(index, x1, x2)
        H = deparameterize_homogeneous(v).reshape(-1, 1, 3, 3)
        return (apply_homography(H, _homogeneous(a)) - b).flatten(1)

    return residuals
