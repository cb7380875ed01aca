"""Motion-only pose refinement (seed section 7): B cameras from their 3D-2D correspondences."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from .. import jacobians
from .._backend import runs_on_cpp
from .._checks import check_same_dtype_device, check_tensor
from ..lm import Loss, SolverOptions, Status
from .minimizer import LMResult, _take, check_chunk_size, levenberg_marquardt


@dataclass
class PoseResult(LMResult):
    """``LMResult`` of ``refine_pose`` (``x = [omega, t]``) with ``omega`` and ``t``, each ``(B, 3)``."""

    omega: torch.Tensor | None = None
    t: torch.Tensor | None = None


def _check_correspondences(
    fn: str, named: dict[str, tuple[torch.Tensor, int]], mask: torch.Tensor | None
) -> tuple[int, int]:
    """Each tensor has shape (B, N, k) for its k, with one B and N; mask is bool (B, N)."""
    B: int | None = None
    N: int | None = None
    for name, (value, k) in named.items():
        check_tensor(fn, name, value)
        if value.dim() != 3 or value.shape[-1] != k or (B is not None and value.shape[:2] != (B, N)):
            want = f"(B, N, {k})" if B is None else f"({B}, {N}, {k})"
            raise ValueError(f"{fn}: argument '{name}' must have shape {want}, got {tuple(value.shape)}")
        B, N = value.shape[:2]
    check_same_dtype_device(fn, {name: value for name, (value, _) in named.items()})
    if mask is not None and (not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool):
        got = mask.dtype if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise TypeError(f"{fn}: argument 'mask' must be a torch.bool tensor, got {got}")
    if mask is not None and tuple(mask.shape) != (B, N):
        raise ValueError(f"{fn}: argument 'mask' must have shape ({B}, {N}), got {tuple(mask.shape)}")
    assert B is not None and N is not None  # at least one tensor was checked
    return B, N


def refine_pose(
    omega: torch.Tensor,
    t: torch.Tensor,
    X: torch.Tensor,
    x: torch.Tensor,
    *,
    mask: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    loss: str = "trivial",
    loss_scale: float = 1.0,
    **options: Any,
) -> PoseResult:
    """Refine B camera poses ``[R(omega) | t]`` from 3D-2D correspondences (motion only).

    Minimizes ``0.5 sum_i rho(|w_i (dehom(R(omega) X_i + t) - x_i)|^2)`` per camera with
    ``levenberg_marquardt`` and the analytic Jacobians of seed section 7
    (``jacobians.project_points_normalized``), one 2-residual block per point.

    A camera with fewer than 3 kept points gets ``Status.TOO_FEW_RESIDUALS``; one with a
    kept point at depth ``<= 0`` at the start gets ``Status.POINTS_BEHIND_CAMERA`` and nan
    costs. Both keep their input pose and leave the rest of the batch alone. Steps that
    would put a kept point behind the camera are rejected.

    Args:
        omega: angle-axis rotations (radians), shape ``(B, 3)``.
        t: translations, shape ``(B, 3)``.
        X: 3D points in world coordinates, shape ``(B, N, 3)``.
        x: observed normalized image points, shape ``(B, N, 2)``.
        mask: boolean ``(B, N)``: false drops a point (ragged problems).
        weights: per-point weights, shape ``(B, N)``, multiplying both residuals of a point.
        loss: ``"trivial"``, ``"huber"`` or ``"cauchy"``, on each point's squared error.
        loss_scale: the loss's scale, in normalized image units.
        **options: further keyword options of ``levenberg_marquardt`` (tolerances, ...).

    Returns:
        ``PoseResult``: ``LMResult`` with ``x = [omega, t] (B, 6)`` and ``omega``, ``t``, each ``(B, 3)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import project_points_normalized
        >>> from torch_imgeom.refine import refine_pose
        >>> g = torch.Generator().manual_seed(0)
        >>> X = torch.randn(4, 20, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 6.0])
        >>> omega, t = 0.1 * torch.randn(4, 3, generator=g, dtype=torch.float64), torch.zeros(4, 3, dtype=torch.float64)
        >>> x = project_points_normalized(omega[:, None], t[:, None], X)
        >>> result = refine_pose(omega + 0.05, t + 0.1, X, x)
        >>> bool(torch.allclose(result.omega, omega, atol=1e-10)), result.final_cost.max() < 1e-20
        (True, tensor(True))
    """
    fn = "refine_pose"
    for name, value in (("omega", omega), ("t", t)):
        check_tensor(fn, name, value)
        if value.dim() != 2 or value.shape[-1] != 3:
            raise ValueError(f"{fn}: argument '{name}' must have shape (B, 3), got {tuple(value.shape)}")
    B, N = _check_correspondences(fn, {"X": (X, 3), "x": (x, 2)}, mask)
    if omega.shape[0] != B or t.shape[0] != B:
        raise ValueError(
            f"{fn}: arguments 'omega' {tuple(omega.shape)} and 't' {tuple(t.shape)} must have B = {B} rows like 'X'"
        )
    check_same_dtype_device(fn, {"omega": omega, "t": t, "X": X})
    if mask is not None and mask.device != X.device:
        raise ValueError(f"{fn}: argument 'mask' must be on {X.device} like 'X', got {mask.device}")
    point_mask = mask if mask is not None else torch.ones(B, N, dtype=torch.bool, device=X.device)
    residual_mask = None if mask is None else mask.repeat_interleave(2, dim=-1)
    residual_weights = None if weights is None else weights.repeat_interleave(2, dim=-1)
    if weights is not None:
        check_tensor(fn, "weights", weights)
        if tuple(weights.shape) != (B, N):
            raise ValueError(f"{fn}: argument 'weights' must have shape ({B}, {N}), got {tuple(weights.shape)}")

    def terms(params: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Residuals (K, 2N), Jacobian (K, 2N, 6) and which kept points are at depth <= 0 (K, N)."""
        projected, J_omega, J_t, _ = jacobians.project_points_normalized(
            params[:, None, :3], params[:, None, 3:], _take(X, index, B)
        )
        # J_t is the dehomogenization Jacobian (eq. 24): its (0, 0) entry is 1 / depth.
        behind = (J_t[..., 0, 0] <= 0) & _take(point_mask, index, B)
        J = torch.cat([J_omega, J_t], dim=-1)
        return (projected - _take(x, index, B)).flatten(1), J.flatten(1, 2), behind

    def residuals(params: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r, J, behind = terms(params, index)
        # nan rejects the step: a point may not cross to behind the camera.
        return torch.where(behind.repeat_interleave(2, dim=-1), torch.nan, r), J

    params0 = torch.cat([omega, t], dim=-1).detach()
    if weights is not None:
        check_same_dtype_device(fn, {"X": X, "weights": weights})
    if runs_on_cpp(fn, [params0, X, x], has_kernel=True):
        keep = torch.ones(B, N, dtype=X.dtype) if weights is None else weights.detach()
        if mask is not None:
            keep = keep * mask
        return _refine_pose_cpp(fn, params0, X, x, keep, mask, point_mask, Loss(loss, loss_scale).check(fn), options)
    with torch.no_grad():
        behind0 = terms(params0, torch.arange(B, device=X.device))[2].any(-1)
    too_few = point_mask.sum(-1) < 3
    result = levenberg_marquardt(
        residuals,
        params0,
        weights=residual_weights,
        mask=residual_mask,
        loss=loss,
        loss_scale=loss_scale,
        residual_block_size=2,
        indexed=True,
        skip=behind0 & ~too_few,
        **options,
    )
    result.status[too_few] = Status.TOO_FEW_RESIDUALS
    result.status[behind0 & ~too_few] = Status.POINTS_BEHIND_CAMERA
    return PoseResult(**vars(result), omega=result.x[:, :3], t=result.x[:, 3:])


#: The options of ``levenberg_marquardt`` that the C++ solve takes (chunk_size: memory only).
_CPP_OPTIONS = (
    "max_iterations",
    "function_tolerance",
    "gradient_tolerance",
    "parameter_tolerance",
    "initial_trust_region_radius",
    "max_trust_region_radius",
    "min_trust_region_radius",
    "min_relative_decrease",
    "min_diagonal",
    "max_diagonal",
)
_LOSS_CODES = {"trivial": 0, "huber": 1, "cauchy": 2}


def _refine_pose_cpp(
    fn: str,
    params0: torch.Tensor,
    X: torch.Tensor,
    x: torch.Tensor,
    keep: torch.Tensor,
    mask: torch.Tensor | None,
    point_mask: torch.Tensor,
    loss: Loss,
    options: dict[str, Any],
) -> PoseResult:
    """Every camera's LM loop in C++ (``csrc/refine_kernels.cpp``): the rules of the batched
    minimizer, one camera at a time, with J never written and no Python per iteration."""
    unknown = sorted(set(options) - set(_CPP_OPTIONS) - {"chunk_size"})
    if unknown:
        raise TypeError(f"{fn}: unexpected keyword argument(s) {', '.join(map(repr, unknown))}")
    check_chunk_size(fn, options.get("chunk_size"))
    settings = SolverOptions(**{k: v for k, v in options.items() if k in _CPP_OPTIONS}, jacobi_scaling=False).check(fn)
    values = [float(getattr(settings, name)) for name in _CPP_OPTIONS]
    empty = torch.empty(0, dtype=torch.bool)
    with torch.no_grad():
        x_out, initial, final, iterations, status = torch.ops.torch_imgeom.refine_pose_lm(
            params0,
            X.detach(),
            x.detach(),
            keep,
            empty if mask is None else mask,
            _LOSS_CODES[loss.name],
            float(loss.scale),
            values,
        )
    if mask is not None or X.shape[1] < 3:  # without a mask every camera has N points
        status.masked_fill_(point_mask.sum(-1) < 3, Status.TOO_FEW_RESIDUALS)
    status.masked_fill_(status == Status.SKIPPED, Status.POINTS_BEHIND_CAMERA)
    return PoseResult(x_out, initial, final, iterations, status, omega=x_out[:, :3], t=x_out[:, 3:])
