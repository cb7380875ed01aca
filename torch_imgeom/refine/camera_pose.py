"""``refine_pose`` with a COLMAP camera model: pixel observations, optionally the intrinsics too
(COLMAP's ``RefineAbsolutePose``). The unknowns per camera are ``[omega, t, free intrinsics]``;
residuals ``project(params, R(omega) X + t) - x`` in pixels, with the model's analytic Jacobians
chained with Rodrigues's; the torch path of the batched minimizer (the C++ LM loop is the
normalized camera's), gradients by the implicit function theorem through autograd.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from .. import cameras as camera_models
from .. import jacobians
from .._checks import check_same_dtype_device, check_tensor
from ..lm import Loss, SolverOptions, Status
from ..lm.implicit import CostModel, wants_gradient
from ..rotation import rotate_angle_axis
from .minimizer import DroppedPoints, LMResult, _Problems, _take, attach_gradient, levenberg_marquardt


def intrinsic_columns(
    model: camera_models.Model, refine_focal_length: bool, refine_principal_point: bool, refine_extra_params: bool
) -> list[int]:
    """The parameters COLMAP refines of ``model`` under these options (its parameter groups:
    focal lengths, principal point, extras; equirectangular has none)."""
    if model.focal == 0:
        return []
    groups = (
        (refine_focal_length, range(0, model.focal)),
        (refine_principal_point, range(model.focal, model.focal + 2)),
        (refine_extra_params, range(model.focal + 2, model.num_params)),
    )
    return [i for wanted, columns in groups if wanted for i in columns]


class _CameraPoseProblems:
    """Residuals and Jacobians of B camera-model pose problems for the batched minimizer."""

    def __init__(
        self,
        model: camera_models.Model,
        params: torch.Tensor,
        free: list[int],
        X: torch.Tensor,
        x: torch.Tensor,
        keep: torch.Tensor | None,
        loss: Loss,
        chunk_size: int | None,
        fn: str,
    ) -> None:
        self.model, self.params, self.X, self.x, self.B = model, params, X, x, X.shape[0]
        self.free = torch.tensor(free, dtype=torch.int64, device=X.device)
        self.loss, self.chunk_size = loss, chunk_size
        self.point_mask = keep != 0 if keep is not None else None
        rows = None if keep is None else keep.repeat_interleave(2, dim=-1)
        self.problems = _Problems(
            fn, self.residuals, X.new_zeros(self.B, 6 + len(free)), rows, loss, 2, True, chunk_size
        )

    def full_params(self, unknowns: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``(K, P)`` the cameras' parameters with the free ones from ``unknowns[:, 6:]``."""
        base = _take(self.params, index, self.B)
        if not self.free.numel():
            return base
        return base.index_copy(-1, self.free, unknowns[:, 6:])

    def terms(self, unknowns: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Residuals (K, 2N), Jacobian (K, 2N, 6 + k), kept points at depth <= 0 or unprojectable (K, N)."""
        X = _take(self.X, index, self.B)
        rotated, J_w, J_v = jacobians.rotate_angle_axis(unknowns[:, None, :3], X)
        del J_v
        camera_point = rotated + unknowns[:, None, 3:6]
        params = self.full_params(unknowns, index)
        predicted, J_params, J_point = self.model.project_op.explicit_jacobians(params[:, None, :], camera_point)
        J = torch.cat([J_point @ J_w, J_point, J_params.index_select(-1, self.free)], dim=-1)
        bad = (camera_point[..., 2] <= 0) | ~torch.isfinite(predicted).all(-1)
        if self.point_mask is not None:
            bad = bad & _take(self.point_mask, index, self.B)
        return (predicted - _take(self.x, index, self.B)).flatten(1), J.flatten(1, 2), bad

    def residuals(self, unknowns: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r, J, bad = self.terms(unknowns, index)
        # nan rejects the step: a kept point may not cross behind the camera or out of the model's domain
        r = torch.where(bad.repeat_interleave(2, dim=-1), torch.nan, r)
        if self.point_mask is not None:  # dropped points may be anything: zero them
            dropped = ~_take(self.point_mask, index, self.B).repeat_interleave(2, dim=-1)
            r = torch.where(dropped, 0.0, r)
            J = torch.where(dropped.unsqueeze(-1), 0.0, J)
        return r, J

    def evaluate_gauss_newton(self, unknowns: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.problems.evaluate(unknowns, index).JtJ


def _differentiable_residuals(
    model: camera_models.Model,
    params: torch.Tensor,
    free: torch.Tensor,
    X: torch.Tensor,
    x: torch.Tensor,
    keep: torch.Tensor | None,
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The residuals (K, 2N) through the ops (analytic backward at every order), differentiable in
    the unknowns and the data (X, x, the fixed intrinsics)."""
    dropped = DroppedPoints(keep)
    B = X.shape[0]

    def residuals(unknowns: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        Xi, xi = dropped.take(index, X, x)
        full = _take(params, index, B)
        if free.numel():
            full = full.index_copy(-1, free, unknowns[:, 6:])
        camera_point = rotate_angle_axis(unknowns[:, None, :3], Xi) + unknowns[:, None, 3:6]
        return (model.project(full[:, None, :], camera_point) - xi).flatten(1)

    return residuals


def refine_camera_pose(
    fn: str,
    omega: torch.Tensor,
    t: torch.Tensor,
    X: torch.Tensor,
    x: torch.Tensor,
    camera_model: str | camera_models.Model,
    camera_params: torch.Tensor,
    free: list[int] | None,
    point_mask: torch.Tensor,
    keep: torch.Tensor | None,
    weights: torch.Tensor | None,
    robust: Loss,
    scale: torch.Tensor | None,
    chunk_size: int | None,
    settings: SolverOptions,
    result_type: Any,
) -> Any:
    """``refine_pose``'s camera-model path (arguments checked there, but for the camera's)."""
    model = camera_models.model(camera_model) if isinstance(camera_model, str) else camera_model
    if not isinstance(model, camera_models.Model):
        raise TypeError(f"{fn}: argument 'camera_model' must be a model name or a cameras.Model, got {model!r}")
    B = X.shape[0]
    check_tensor(fn, "camera_params", camera_params)
    P = model.num_params
    if camera_params.shape not in ((P,), (B, P)):
        raise ValueError(
            f"{fn}: argument 'camera_params' must have shape ({P},) or ({B}, {P}) for {model.name}, "
            f"got {tuple(camera_params.shape)}"
        )
    check_same_dtype_device(fn, {"X": X, "camera_params": camera_params})
    params = camera_params.expand(B, P)
    free_columns = [] if free is None else free
    free_index = torch.tensor(free_columns, dtype=torch.int64, device=X.device)
    unknowns0 = torch.cat([omega, t, params[:, free_columns]], dim=-1)
    grad_wanted = wants_gradient(settings.backward, (unknowns0, X, x, weights, scale, params))
    if grad_wanted and settings.backward == "unroll":
        raise NotImplementedError(f"{fn}: backward='unroll' is not implemented with a camera model; use 'implicit'")
    detached_keep = None if keep is None else keep.detach()
    problems = _CameraPoseProblems(
        model, params.detach(), free_columns, X.detach(), x.detach(), detached_keep, robust, chunk_size, fn
    )
    start = unknowns0.detach()
    with torch.no_grad():
        bad0 = problems.terms(start, torch.arange(B, device=X.device))[2].any(-1)
    too_few = point_mask.sum(-1) < (7 + len(free_columns)) // 2  # 2 residuals per point, 6 + k unknowns
    result: LMResult = levenberg_marquardt(
        problems.residuals,
        start,
        weights=problems.problems.keep,
        loss=robust.name,
        loss_scale=robust.scale,
        residual_block_size=2,
        indexed=True,
        chunk_size=chunk_size,
        skip=bad0 & ~too_few,
        options=settings,
    )
    result.status[too_few] = Status.TOO_FEW_RESIDUALS
    result.status[bad0 & ~too_few] = Status.POINTS_BEHIND_CAMERA
    result._gauss_newton = problems.evaluate_gauss_newton
    if grad_wanted:
        model_cost = CostModel(
            _differentiable_residuals(model, params, free_index, X, x, keep),
            None if keep is None else keep.repeat_interleave(2, dim=-1),
            robust,
            scale,
            2,
            tuple(d for d in (X, x, weights, scale, params) if d is not None and d.requires_grad),
        )
        attach_gradient(fn, result, model_cost, unknowns0, settings)
    out = result_type(**vars(result))
    out.omega, out.t = out.x[:, :3], out.x[:, 3:6]
    refined = params.index_copy(-1, free_index, out.x[:, 6:]) if free_columns else params.clone()
    out.camera_params = refined
    return out
