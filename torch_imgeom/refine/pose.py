"""Motion-only pose refinement (seed section 7): B cameras from their 3D-2D correspondences."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from .. import cameras as camera_models
from .. import jacobians
from .._backend import runs_on_cpp
from .._checks import check_bool, check_same_dtype_device, check_tensor
from .._linalg import squared_norm
from ..lm import Loss, SolverOptions, Status
from ..lm.implicit import CostModel, Hessian, Pullback, wants_gradient
from ..lm.losses import LOSS_CODES
from ..lm.options import CPP_OPTIONS
from ..projection import project_points_normalized
from ..rotation import rotation_and_left_jacobian
from .camera_pose import intrinsic_columns, refine_camera_pose
from .minimizer import (
    BATCHED_OPTIONS,
    DroppedPoints,
    LMResult,
    _Problems,
    _take,
    attach_gradient,
    check_chunk_size,
    check_solver_dtype,
    levenberg_marquardt,
)


@dataclass
class PoseResult(LMResult):
    """``LMResult`` of ``refine_pose`` (``x = [omega, t]``, with a camera model ``[omega, t, free
    intrinsics]``) with ``omega`` and ``t``, each ``(B, 3)``, and with a camera model the cameras'
    parameters ``camera_params (B, P)`` (the refined ones where asked, the others as given)."""

    omega: torch.Tensor | None = None
    t: torch.Tensor | None = None
    camera_params: torch.Tensor | None = None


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
    loss_scale: float | torch.Tensor = 1.0,
    camera_model: str | Any | None = None,
    camera_params: torch.Tensor | None = None,
    refine_focal_length: bool = False,
    refine_principal_point: bool = False,
    refine_extra_params: bool = False,
    chunk_size: int | None = 512,
    options: SolverOptions | None = None,
    **overrides: Any,
) -> PoseResult:
    """Refine B camera poses ``[R(omega) | t]`` from 3D-2D correspondences (motion only).

    With ``camera_model`` (a COLMAP model of ``torch_imgeom.cameras``) and its ``camera_params``,
    ``x`` is in pixels and the residual is ``project(params, R(omega) X + t) - x``: COLMAP's
    ``RefineAbsolutePose``, optionally refining the intrinsics (``refine_focal_length``,
    ``refine_principal_point``, ``refine_extra_params``: COLMAP's parameter groups). That path
    runs the batched torch minimizer with the model's analytic Jacobians; its gradients come
    from the implicit function theorem through autograd (``"unroll"`` raises), in the data and
    in ``camera_params`` (the fixed ones too).

    Minimizes ``0.5 sum_i rho(|w_i (dehom(R(omega) X_i + t) - x_i)|^2)`` per camera with
    ``levenberg_marquardt`` and the analytic Jacobians of seed section 7
    (``jacobians.project_points_normalized``), one 2-residual block per point.

    A camera with fewer than 3 kept points gets ``Status.TOO_FEW_RESIDUALS``; one with a
    kept point at depth ``<= 0`` at the start gets ``Status.POINTS_BEHIND_CAMERA`` and nan
    costs. Both keep their input pose and leave the rest of the batch alone. Steps that
    would put a kept point behind the camera are rejected.

    Gradients: ``omega``, ``t``, ``x`` and the costs are differentiable in ``X``, ``x``,
    ``weights`` and a tensor ``loss_scale`` (``docs/differentiable_solvers.md``). The default
    ``backward="implicit"`` is the implicit function theorem with the full Hessian, exact
    where ``gradient_exact``; ``"gauss_newton"`` (``J^T J`` for the Hessian) approximates it;
    ``"unroll"`` differentiates the iterations (torch path); ``"none"`` returns detached
    results. The starting pose gets a zero gradient; a camera that was not solved (the
    statuses above, a numerical failure) gets zero gradients. ``covariance()`` gives each
    pose's ``(6, 6)`` covariance (Ceres's convention).

    Args:
        omega: starting angle-axis rotations (radians), shape ``(B, 3)``.
        t: starting translations, shape ``(B, 3)``.
        X: 3D points in world coordinates, shape ``(B, N, 3)``.
        x: observed normalized image points, shape ``(B, N, 2)`` (pixels with a camera model).
        mask: boolean ``(B, N)``: false drops a point (ragged problems).
        weights: per-point weights, shape ``(B, N)``, multiplying both residuals of a point.
        loss: ``"trivial"``, ``"huber"`` or ``"cauchy"``, on each point's squared error.
        loss_scale: the loss's scale, in normalized image units (pixels with a camera model): a
            positive finite number or a 0-dim tensor.
        camera_model: a ``torch_imgeom.cameras`` model or its name (``"OPENCV"``), or None
            (the normalized camera).
        camera_params: the model's parameters (COLMAP's order), ``(P,)`` for every camera or ``(B, P)``.
        refine_focal_length, refine_principal_point, refine_extra_params: refine these intrinsics
            per camera too (with a camera model).
        chunk_size: cameras evaluated per call on the torch path (memory only).
        options: a ``torch_imgeom.lm.SolverOptions`` (Ceres's defaults when None).
        **overrides: ``SolverOptions`` fields overriding ``options`` (tolerances,
            ``max_iterations``, ``backward``, ...), as in ``levenberg_marquardt``.

    Returns:
        ``PoseResult``: ``LMResult`` with ``x = [omega, t] (B, 6)`` (with a camera model
        ``(B, 6 + k)``, the free intrinsics last) and ``omega``, ``t``, each ``(B, 3)``.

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
        >>> x.requires_grad_(True)  # observations from a network, say
        tensor(...)
        >>> result = refine_pose(omega + 0.05, t + 0.1, X, x)
        >>> result.t.sum().backward()
        >>> x.grad.shape, bool(result.gradient_exact.all())
        (torch.Size([4, 20, 2]), True)
    """
    fn = "refine_pose"
    for name, value in (("omega", omega), ("t", t), ("X", X), ("x", x)):
        check_solver_dtype(fn, name, value)
    for name, value in (("omega", omega), ("t", t)):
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
    if weights is not None:
        check_tensor(fn, "weights", weights)
        if tuple(weights.shape) != (B, N):
            raise ValueError(f"{fn}: argument 'weights' must have shape ({B}, {N}), got {tuple(weights.shape)}")
        check_same_dtype_device(fn, {"X": X, "weights": weights})
    settings = SolverOptions.merged(fn, options, overrides, BATCHED_OPTIONS)
    robust, scale = Loss.from_arguments(fn, loss, loss_scale)
    robust.check_range(fn, X.dtype)
    check_chunk_size(fn, chunk_size)
    for name, flag in (
        ("refine_focal_length", refine_focal_length),
        ("refine_principal_point", refine_principal_point),
        ("refine_extra_params", refine_extra_params),
    ):
        check_bool(fn, name, flag)
    if camera_model is None and (
        camera_params is not None or refine_focal_length or refine_principal_point or refine_extra_params
    ):
        raise ValueError(f"{fn}: camera_params and refine_* need a camera_model (the normalized camera has none)")
    params0 = torch.cat([omega, t], dim=-1)
    grad_wanted = wants_gradient(settings.backward, (params0, X, x, weights, scale))
    point_mask = mask if mask is not None else torch.ones(B, N, dtype=torch.bool, device=X.device)
    # The points that count (weights times mask), per point; live: it carries the weights' gradient.
    keep = (
        None
        if weights is None and mask is None
        else (
            (weights if weights is not None else torch.ones(B, N, dtype=X.dtype, device=X.device))
            * (point_mask if mask is not None else 1.0)
        )
    )
    if camera_model is not None:
        if camera_params is None:
            raise ValueError(f"{fn}: camera_model given without camera_params")
        spec = camera_models.model(camera_model) if isinstance(camera_model, str) else camera_model
        free = (
            intrinsic_columns(spec, refine_focal_length, refine_principal_point, refine_extra_params)
            if isinstance(spec, camera_models.Model)
            else None
        )
        return refine_camera_pose(
            fn, omega, t, X, x, spec, camera_params, free, point_mask, keep, weights, robust, scale,
            chunk_size, settings, PoseResult,
        )  # fmt: skip
    unroll = grad_wanted and settings.backward == "unroll"
    # The forward solves on detached data (the gradient is attached after), unless unrolled.
    data = (X, x, keep) if unroll else (X.detach(), x.detach(), None if keep is None else keep.detach())
    problems = _PoseProblems(fn, *data, robust, chunk_size)
    cpp = runs_on_cpp(fn, [params0, X, x], has_kernel=True)
    if not unroll and cpp:
        result = _refine_pose_cpp(params0.detach(), data[0], data[1], data[2], mask, point_mask, robust, settings)
    else:
        result = _refine_pose_torch(
            problems, params0 if unroll else params0.detach(), point_mask, scale if unroll else None, settings
        )
    if unroll:  # covariance() evaluates J~^T J~ on the detached data
        detached_keep = None if keep is None else keep.detach()
        problems = _PoseProblems(fn, X.detach(), x.detach(), detached_keep, robust, chunk_size)
    result._gauss_newton = problems.evaluate_gauss_newton
    if grad_wanted and not unroll:
        model = CostModel(
            _pose_residuals(X, x, keep),
            _rows_of_points(keep),
            robust,
            scale,
            2,
            tuple(d for d in (X, x, weights, scale) if d is not None),
            _pose_hessian(X.detach(), x.detach(), None if keep is None else keep.detach(), robust, scale, cpp),
            _pose_pullback(X, x, keep, robust, scale, cpp),
        )
        attach_gradient(fn, result, model, params0, settings)
    result.omega, result.t = result.x[:, :3], result.x[:, 3:]
    return result


def _rows_of_points(keep: torch.Tensor | None) -> torch.Tensor | None:
    """Per-point weights (B, N) as per-residual ones (B, 2N)."""
    return None if keep is None else keep.repeat_interleave(2, dim=-1)


def _pose_residuals(
    X: torch.Tensor, x: torch.Tensor, keep: torch.Tensor | None
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The residuals (K, 2N) differentiable in the pose, X and x (by the op's analytic backward);
    dropped points as ``DroppedPoints`` says."""
    dropped = DroppedPoints(keep)

    def residuals(params: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        Xi, xi = dropped.take(index, X, x)
        return (project_points_normalized(params[:, None, :3], params[:, None, 3:], Xi) - xi).flatten(1)

    return residuals


@dataclass
class _PosePoints:
    """Per point at a pose (``K`` cameras, ``N`` points): ``Y = R X``, ``P = Y + t``, ``1/z``, the
    residual ``r``, the weight ``w``, ``|r|^2``, ``s = w^2 |r|^2``, ``rho(s)``, ``rho'(s)``, ``rho''(s)``, the rows
    ``D_0, D_1`` of ``D = dpi/dP`` and ``D^T r``; per camera ``R`` and ``J_l``. What the closed-form
    Hessian and backward share; dropped points replaced as ``DroppedPoints`` says (weight 0)."""

    R: torch.Tensor
    Jl: torch.Tensor
    Y: torch.Tensor
    P: torch.Tensor
    iz: torch.Tensor
    r: torch.Tensor
    w: torch.Tensor
    r2: torch.Tensor
    s: torch.Tensor
    rho: torch.Tensor
    rho1: torch.Tensor
    rho2: torch.Tensor
    D0: torch.Tensor
    D1: torch.Tensor
    Dr: torch.Tensor

    @classmethod
    def at(
        cls,
        params: torch.Tensor,
        index: torch.Tensor,
        X: torch.Tensor,
        x: torch.Tensor,
        keep: torch.Tensor | None,
        dropped: DroppedPoints,
        loss: Loss,
        scale: torch.Tensor | None,
    ) -> _PosePoints:
        with torch.no_grad():
            Xi, xi = dropped.take(index, X.detach(), x.detach())
            R, Jl = rotation_and_left_jacobian(params[:, :3])
            Y = (R.unsqueeze(1) @ Xi.unsqueeze(-1)).squeeze(-1)
            P = Y + params[:, None, 3:]
            iz = 1.0 / P[..., 2]
            r = P[..., :2] * iz.unsqueeze(-1) - xi
            w = torch.ones_like(iz) if keep is None else _take(keep.detach(), index, X.shape[0])
            r2 = squared_norm(r)
            s = w * w * r2
            a = None if scale is None else scale.detach()
            if loss.trivial:
                rho, rho1, rho2 = s, torch.ones_like(s), torch.zeros_like(s)
            else:
                rho, rho1 = loss.rho(s, a)
                rho2 = loss.rho_second(s, a)
            D0 = torch.stack([iz, torch.zeros_like(iz), -P[..., 0] * iz * iz], dim=-1)
            D1 = torch.stack([torch.zeros_like(iz), iz, -P[..., 1] * iz * iz], dim=-1)
            Dr = D0 * r[..., :1] + D1 * r[..., 1:]
        return cls(R, Jl, Y, P, iz, r, w, r2, s, rho, rho1, rho2, D0, D1, Dr)


def _pose_hessian(
    X: torch.Tensor, x: torch.Tensor, keep: torch.Tensor | None, loss: Loss, scale: torch.Tensor | None, cpp: bool
) -> Hessian:
    """The cost, its gradient and full Hessian in ``[omega, t]``, in closed form (no autograd):
    ``csrc/refine_loops.h``'s ``hessian_lanes`` per camera when ``cpp``, else these torch ops.

    In the left perturbation ``R = exp([a]_x) R(omega)``, ``t + b`` of the pose, with ``Y = R X``,
    ``P = Y + t``, ``r = pi(P) - x``, ``D = dpi/dP``: ``dP/d(a, b) = G = [-[Y]_x, I]``,
    ``d^2 P/da_j da_k = (e_k Y_j + e_j Y_k) / 2 - delta_jk Y`` (the ``A^2 / 2`` of ``exp(A)``), and
    for ``F = 0.5 rho(w^2 |r|^2)`` with ``u = rho' w^2 r``:
    ``H = sum rho' w^2 J^T J + 2 rho'' w^4 (J^T r)(J^T r)^T + G^T T G + [(c Y^T + Y c^T)/2 - (c.Y) I]_aa``,
    ``J = D G``, ``T = sum_k u_k d^2 pi_k/dP^2``, ``c = D^T u``. Then ``(a, b) = (J_l(omega) domega, dt)``
    gives ``g = M^T g_ab``, ``H = M^T H_ab M`` with ``M = diag(J_l, I)`` (the term ``g . d^2(a)/domega^2``
    is dropped: it is of the size of ``g``, which the implicit gradient takes where it is ~0).
    Checked against autograd's double backward in the tests.
    """
    if cpp:
        return _cpp_pose_hessian(X, x, keep, loss, scale)
    dropped = DroppedPoints(keep)

    def hessian(params: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pts = _PosePoints.at(params, index, X, x, keep, dropped, loss, scale)
        Y, P, iz, r, Jl, D0, D1, Dr = pts.Y, pts.P, pts.iz, pts.r, pts.Jl, pts.D0, pts.D1, pts.Dr
        w2, rho1, rho2 = pts.w * pts.w, pts.rho1, pts.rho2
        with torch.no_grad():
            # Per point everything is a cross product: G^T v = [Y x v; v] for G = [-[Y]_x, I], so
            # the rows of J = D G are [Y x D_k, D_k]; sums over points are one matmul per camera.

            def G_t(v: torch.Tensor) -> torch.Tensor:
                return torch.cat([torch.linalg.cross(Y, v), v], dim=-1)

            J = torch.stack([G_t(D0), G_t(D1)], dim=2).flatten(1, 2)  # (K, 2N, 6)
            alpha = rho1 * w2
            Jr = G_t(Dr)  # J^T r, (K, N, 6)
            g = (alpha.unsqueeze(-1) * Jr).sum(1)
            u0, u1 = alpha * r[..., 0], alpha * r[..., 1]
            # T = sum_k u_k d^2 pi_k / dP^2 = e3 tau^T + tau e3^T
            tau = torch.stack([-u0 * iz * iz, -u1 * iz * iz, (u0 * P[..., 0] + u1 * P[..., 1]) * iz * iz * iz], dim=-1)
            q, p = G_t(torch.zeros_like(tau).index_fill_(-1, torch.tensor([2], device=X.device), 1.0)), G_t(tau)
            qp = q.transpose(-1, -2) @ p
            beta = 2.0 * rho2 * w2 * w2
            H = (
                J.transpose(-1, -2) @ (alpha.repeat_interleave(2, dim=-1).unsqueeze(-1) * J)
                + Jr.transpose(-1, -2) @ (beta.unsqueeze(-1) * Jr)
                + qp
                + qp.transpose(-1, -2)
            )
            c = alpha.unsqueeze(-1) * Dr  # D^T u
            cY = c.transpose(-1, -2) @ Y  # sum c Y^T, (K, 3, 3)
            eye = torch.eye(3, dtype=X.dtype, device=X.device)
            H[:, :3, :3] += 0.5 * (cY + cY.transpose(-1, -2)) - (c * Y).sum((1, 2))[:, None, None] * eye
            M = torch.zeros_like(H)
            M[:, :3, :3] = Jl
            M[:, 3:, 3:] = torch.eye(3, dtype=X.dtype, device=X.device)
            Mt = M.transpose(-1, -2)
            return 0.5 * pts.rho.sum(-1), (Mt @ g.unsqueeze(-1)).squeeze(-1), Mt @ H @ M

    return hessian


def _cpp_loss(loss: Loss, scale: torch.Tensor | None) -> tuple[int, float]:
    """The C++ ops' loss code and scale."""
    return _LOSS_CODES[loss.name], float(loss.scale if scale is None else scale.detach())


def _cpp_keep(X: torch.Tensor, keep: torch.Tensor | None) -> torch.Tensor:
    return torch.ones(X.shape[:2], dtype=X.dtype) if keep is None else keep.detach()


def _cpp_pose_hessian(
    X: torch.Tensor, x: torch.Tensor, keep: torch.Tensor | None, loss: Loss, scale: torch.Tensor | None
) -> Hessian:
    code, a = _cpp_loss(loss, scale)
    X, x, kept = X.detach(), x.detach(), _cpp_keep(X, keep)

    def hessian(params: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return torch.ops.torch_imgeom.refine_pose_hessian(params.detach(), index, X, x, kept, code, a)

    return hessian


def _loss_derivatives_in_scale(
    loss: Loss, s: torch.Tensor, scale: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(d rho / d a, d rho' / d a)`` of squared norms ``s`` (0 for trivial and inside Huber)."""
    a = loss.scale if scale is None else scale.detach()
    zero = torch.zeros_like(s)
    if loss.name == "huber":
        outside = s > a * a
        root = torch.sqrt(torch.where(outside, s, torch.ones_like(s)))
        return torch.where(outside, 2.0 * root - 2.0 * a, zero), torch.where(outside, 1.0 / root, zero)
    if loss.name == "cauchy":
        q = 1.0 + s / (a * a)
        return 2.0 * a * torch.log1p(s / (a * a)) - 2.0 * (s / a) / q, (2.0 * s / (a * a * a)) / (q * q)
    return zero, zero


def _pose_pullback(
    X: torch.Tensor, x: torch.Tensor, keep: torch.Tensor | None, loss: Loss, scale: torch.Tensor | None, cpp: bool
) -> Pullback:
    """``pullback(params, index, lam, c_bar)``: the gradients in ``X``, ``x``, ``keep`` and ``scale``
    of ``-lam . g + c_bar F`` (a ``Pullback``), in closed form (no double backward):
    ``csrc/refine_loops.h``'s ``pullback_lanes`` per camera when ``cpp``, else these torch ops.

    With ``mu = M lam`` (the left perturbation's coordinates, ``M = diag(J_l, I)``), ``lam . g =
    sum_i rho'_i w_i^2 (a_i . r_i)``, ``a_i = D_i q_i``, ``q_i = mu_a x Y_i + mu_b``; per point, with
    ``e = a . r``: ``d/dx = -(2 rho'' w^4 e r + rho' w^2 a)``, ``d/dw = 2 w e (rho'' w^2 |r|^2 + rho')``,
    ``d/dX = R^T [2 rho'' w^4 e D^T r + rho' w^2 ((d(D q)/dP)^T r + (D^T r) x mu_a + D^T a)]``,
    ``d/da = (d rho'/d a) w^2 e``; and ``F = rho / 2``: ``dF/dx = -rho' w^2 r``, ``dF/dw = rho' w |r|^2``,
    ``dF/dX = rho' w^2 R^T D^T r``, ``dF/da = (d rho / d a) / 2``. Checked against autograd in the tests.
    """
    if cpp:
        return _cpp_pose_pullback(X, x, keep, loss, scale)
    dropped = DroppedPoints(keep)
    B = X.shape[0]

    def pullback(
        params: torch.Tensor, index: torch.Tensor, lam: torch.Tensor | None, c_bar: torch.Tensor | None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        pts = _PosePoints.at(params, index, X, x, keep, dropped, loss, scale)
        R, Jl, Y, P, iz, r, w, r2, s = pts.R, pts.Jl, pts.Y, pts.P, pts.iz, pts.r, pts.w, pts.r2, pts.s
        rho1, rho2, D0, D1, Dr, w2 = pts.rho1, pts.rho2, pts.D0, pts.D1, pts.Dr, pts.w * pts.w
        with torch.no_grad():
            drho_da, drho1_da = _loss_derivatives_in_scale(loss, s, scale)
            cb = torch.zeros_like(iz[:, 0]) if c_bar is None else c_bar
            # The costs' part (envelope): c_bar dF/dtheta.
            x_bar = -(cb[:, None, None] * (rho1 * w2).unsqueeze(-1)) * r
            w_bar = cb[:, None] * rho1 * w * r2
            P_bar = cb[:, None, None] * (rho1 * w2).unsqueeze(-1) * Dr  # d/dP, R^T applied at the end
            a_bar = (cb[:, None] * 0.5 * drho_da).sum().reshape(())
            if lam is not None:
                mu_a = (Jl @ lam[:, :3].unsqueeze(-1)).squeeze(-1)[:, None, :].expand_as(Y)
                mu_b = lam[:, None, 3:].expand_as(Y)
                q = torch.linalg.cross(mu_a, Y, dim=-1) + mu_b
                a = torch.stack([(D0 * q).sum(-1), (D1 * q).sum(-1)], dim=-1)
                e = (a * r).sum(-1)
                alpha = rho1 * w2
                beta = 2.0 * rho2 * w2 * w2 * e
                x_bar = x_bar + beta.unsqueeze(-1) * r + alpha.unsqueeze(-1) * a
                w_bar = w_bar - 2.0 * w * e * (rho2 * w2 * r2 + rho1)
                # (d(D q)/dP)^T r: rows of d(Dq)_k/dP = [-q2/z^2, 0, -q0/z^2 + 2 P0 q2/z^3] (k = 0), likewise k = 1.
                iz2 = iz * iz
                dDq = torch.stack(
                    [
                        -r[..., 0] * q[..., 2] * iz2,
                        -r[..., 1] * q[..., 2] * iz2,
                        r[..., 0] * (-q[..., 0] * iz2 + 2.0 * P[..., 0] * q[..., 2] * iz2 * iz)
                        + r[..., 1] * (-q[..., 1] * iz2 + 2.0 * P[..., 1] * q[..., 2] * iz2 * iz),
                    ],
                    dim=-1,
                )
                Da = D0 * a[..., :1] + D1 * a[..., 1:]
                dG = beta.unsqueeze(-1) * Dr + alpha.unsqueeze(-1) * (dDq + torch.linalg.cross(Dr, mu_a, dim=-1) + Da)
                P_bar = P_bar - dG
                a_bar = a_bar - (drho1_da * w2 * e).sum()
            X_bar = (P_bar.unsqueeze(-2) @ R.unsqueeze(1)).squeeze(-2)  # R^T P_bar, rows
            if dropped.dropped is not None:
                gone = _take(dropped.dropped, index, B)
                x_bar, X_bar = x_bar.masked_fill(gone.unsqueeze(-1), 0.0), X_bar.masked_fill(gone.unsqueeze(-1), 0.0)
                w_bar = w_bar.masked_fill(gone, 0.0)
        pairs = [(_take(x, index, B), x_bar), (_take(X, index, B), X_bar)]
        if keep is not None:
            pairs.append((_take(keep, index, B), w_bar))
        if scale is not None:
            pairs.append((scale, a_bar))
        return pairs

    return pullback


def _cpp_pose_pullback(
    X: torch.Tensor, x: torch.Tensor, keep: torch.Tensor | None, loss: Loss, scale: torch.Tensor | None
) -> Pullback:
    code, a = _cpp_loss(loss, scale)
    kept = _cpp_keep(X, keep)

    def pullback(
        params: torch.Tensor, index: torch.Tensor, lam: torch.Tensor | None, c_bar: torch.Tensor | None
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        zeros = params.new_zeros(params.shape[0])
        X_bar, x_bar, w_bar, a_bar = torch.ops.torch_imgeom.refine_pose_pullback(
            params.detach(),
            index,
            X.detach(),
            x.detach(),
            kept,
            code,
            a,
            torch.zeros_like(params) if lam is None else lam,
            zeros if c_bar is None else c_bar.detach(),
        )
        pairs = [(x, x_bar), (X, X_bar)]
        if keep is not None:
            pairs.append((keep, w_bar))
        if scale is not None:
            pairs.append((scale, a_bar.sum()))
        return pairs

    return pullback


class _PoseProblems:
    """The pose problems' residuals and Jacobians for the batched minimizer (and J~^T J~)."""

    def __init__(
        self, fn: str, X: torch.Tensor, x: torch.Tensor, keep: torch.Tensor | None, loss: Loss, chunk_size: int | None
    ) -> None:
        self.X, self.x, self.B, self.loss, self.chunk_size = X, x, X.shape[0], loss, chunk_size
        self.point_mask = keep != 0 if keep is not None else None
        self.problems = _Problems(
            fn,
            self.residuals,
            torch.zeros(self.B, 6, dtype=X.dtype, device=X.device),
            _rows_of_points(keep),
            loss,
            2,
            True,
            chunk_size,
        )

    def terms(self, params: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Residuals (K, 2N), Jacobian (K, 2N, 6) and which kept points are at depth <= 0 (K, N)."""
        projected, J_omega, J_t, _ = jacobians.project_points_normalized(
            params[:, None, :3], params[:, None, 3:], _take(self.X, index, self.B)
        )
        # J_t is the dehomogenization Jacobian (eq. 24): its (0, 0) entry is 1 / depth.
        behind = J_t[..., 0, 0] <= 0
        if self.point_mask is not None:
            behind = behind & _take(self.point_mask, index, self.B)
        J = torch.cat([J_omega, J_t], dim=-1)
        return (projected - _take(self.x, index, self.B)).flatten(1), J.flatten(1, 2), behind

    def residuals(self, params: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r, J, behind = self.terms(params, index)
        # nan rejects the step: a point may not cross to behind the camera.
        return torch.where(behind.repeat_interleave(2, dim=-1), torch.nan, r), J

    def evaluate_gauss_newton(self, params: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.problems.evaluate(params, index).JtJ


def _refine_pose_torch(
    problems: _PoseProblems,
    params0: torch.Tensor,
    point_mask: torch.Tensor,
    scale: torch.Tensor | None,
    settings: SolverOptions,
) -> PoseResult:
    """The batched minimizer (``levenberg_marquardt``) on the pose problems."""
    X, x, B = problems.X, problems.x, problems.B
    with torch.no_grad():
        behind0 = problems.terms(params0.detach(), torch.arange(B, device=X.device))[2].any(-1)
    too_few = point_mask.sum(-1) < 3
    result = levenberg_marquardt(
        problems.residuals,
        params0,
        params=[d for d in (X, x) if d.requires_grad],
        weights=problems.problems.keep,
        loss=problems.loss.name,
        loss_scale=problems.loss.scale if scale is None else scale,
        residual_block_size=2,
        indexed=True,
        chunk_size=problems.chunk_size,
        skip=behind0 & ~too_few,
        options=settings,
    )
    result.status[too_few] = Status.TOO_FEW_RESIDUALS
    result.status[behind0 & ~too_few] = Status.POINTS_BEHIND_CAMERA
    return PoseResult(**vars(result))


#: The options of ``levenberg_marquardt`` that the C++ solve takes (chunk_size: memory only).
_CPP_OPTIONS = CPP_OPTIONS
_LOSS_CODES = LOSS_CODES


def _refine_pose_cpp(
    params0: torch.Tensor,
    X: torch.Tensor,
    x: torch.Tensor,
    keep: torch.Tensor | None,
    mask: torch.Tensor | None,
    point_mask: torch.Tensor,
    loss: Loss,
    settings: SolverOptions,
) -> PoseResult:
    """Every camera's LM loop in C++ (``csrc/refine_kernels.cpp``): the rules of the batched
    minimizer, one camera at a time, with J never written and no Python per iteration."""
    values = [float(getattr(settings, name)) for name in _CPP_OPTIONS]
    empty = torch.empty(0, dtype=torch.bool)
    N = X.shape[1]
    with torch.no_grad():
        x_out, initial, final, iterations, status = torch.ops.torch_imgeom.refine_pose_lm(
            params0,
            X,
            x,
            _cpp_keep(X, keep),
            empty if mask is None else mask,
            _LOSS_CODES[loss.name],
            float(loss.scale),
            values,
        )
    if mask is not None or N < 3:  # without a mask every camera has N points
        status.masked_fill_(point_mask.sum(-1) < 3, Status.TOO_FEW_RESIDUALS)
    status.masked_fill_(status == Status.SKIPPED, Status.POINTS_BEHIND_CAMERA)
    return PoseResult(x_out, initial, final, iterations, status)
