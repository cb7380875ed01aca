"""Batched nonlinear least squares: B independent small dense problems solved at once.

``levenberg_marquardt`` is a trust-region Levenberg-Marquardt solver in the manner of
Ceres Solver's ``TrustRegionMinimizer`` with its ``LevenbergMarquardtStrategy``; every
problem of the batch has its own trust-region radius, its own convergence tests and its
own status, and a problem that has terminated is no longer touched. ``refine_pose`` and
``refine_homography`` build on it with the analytic Jacobians of ``torch_imgeom.jacobians``
(seed sections 7, and 2 chained with 8); ``homography_dlt`` gives the usual starting point
for the latter. See ``docs/refine.md`` for the exact algorithm.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from . import jacobians
from ._checks import check_same_dtype_device, check_tensor, check_trailing
from .homogeneous import deparameterize_homogeneous, normalize_homogeneous_parameter, parameterize_homogeneous

ResidualFn = Callable[..., tuple[torch.Tensor, torch.Tensor]]
UpdateFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class Status(enum.IntEnum):
    """Why a problem stopped. The first four are convergence, as in Ceres."""

    RUNNING = 0
    FUNCTION_TOLERANCE = 1
    GRADIENT_TOLERANCE = 2
    PARAMETER_TOLERANCE = 3
    MIN_TRUST_REGION_RADIUS = 4
    MAX_ITERATIONS = 5
    NUMERICAL_FAILURE = 6
    TOO_FEW_RESIDUALS = 7
    POINTS_BEHIND_CAMERA = 8
    SKIPPED = 9


_CONVERGED = (
    Status.FUNCTION_TOLERANCE,
    Status.GRADIENT_TOLERANCE,
    Status.PARAMETER_TOLERANCE,
    Status.MIN_TRUST_REGION_RADIUS,
)


@dataclass
class LMResult:
    """Per-problem outcome of ``levenberg_marquardt``.

    Attributes:
        x: solutions, shape ``(B, P)``.
        initial_cost: ``0.5 * sum rho(|w r|^2)`` at ``x0``, shape ``(B,)`` (Ceres's cost).
        final_cost: the same at ``x``, shape ``(B,)``.
        iterations: iterations taken (accepted and rejected steps), shape ``(B,)``, int64.
        status: ``Status`` codes, shape ``(B,)``, int64.
    """

    x: torch.Tensor
    initial_cost: torch.Tensor
    final_cost: torch.Tensor
    iterations: torch.Tensor
    status: torch.Tensor

    @property
    def converged(self) -> torch.Tensor:
        """Boolean ``(B,)``: the problem stopped on a convergence test."""
        return torch.isin(self.status, torch.tensor([int(s) for s in _CONVERGED], device=self.status.device))

    def status_names(self) -> list[str]:
        """The status of each problem as a name, e.g. ``'FUNCTION_TOLERANCE'``."""
        return [Status(int(s)).name for s in self.status.tolist()]


@dataclass
class PoseResult(LMResult):
    """``LMResult`` of ``refine_pose`` (``x = [omega, t]``) with ``omega`` and ``t``, each ``(B, 3)``."""

    omega: torch.Tensor | None = None
    t: torch.Tensor | None = None


@dataclass
class HomographyResult(LMResult):
    """``LMResult`` of ``refine_homography`` (``x`` the 8 sphere parameters) with ``H (B, 3, 3)``.

    ``H`` has unit Frobenius norm (the deparameterized unit 9-vector, row by row).
    """

    H: torch.Tensor | None = None


# --- robust losses -------------------------------------------------------------------

_LOSSES = ("trivial", "huber", "cauchy")


def _robust(loss: str, scale: float, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """rho(s) and rho'(s) of a squared block norm s, with Ceres's definitions."""
    a2 = scale * scale
    if loss == "huber":
        inside = s <= a2
        root = torch.sqrt(torch.where(inside, torch.full_like(s, a2), s))
        rho = torch.where(inside, s, 2.0 * scale * root - a2)
        return rho, torch.where(inside, torch.ones_like(s), scale / root)
    # cauchy
    return a2 * torch.log1p(s / a2), 1.0 / (1.0 + s / a2)


# --- the solver ----------------------------------------------------------------------


def _check_options(**options: float) -> None:
    for name, value in options.items():
        if not (isinstance(value, int | float) and value > 0):
            raise ValueError(f"levenberg_marquardt: '{name}' must be a positive number, got {value!r}")


def levenberg_marquardt(
    residual_fn: ResidualFn,
    x0: torch.Tensor,
    *,
    weights: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    loss: str = "trivial",
    loss_scale: float = 1.0,
    residual_block_size: int = 1,
    update_fn: UpdateFn | None = None,
    indexed: bool = False,
    chunk_size: int | None = 512,
    skip: torch.Tensor | None = None,
    max_iterations: int = 50,
    function_tolerance: float = 1e-6,
    gradient_tolerance: float = 1e-10,
    parameter_tolerance: float = 1e-8,
    initial_trust_region_radius: float = 1e4,
    max_trust_region_radius: float = 1e16,
    min_trust_region_radius: float = 1e-32,
    min_relative_decrease: float = 1e-3,
    min_diagonal: float = 1e-6,
    max_diagonal: float = 1e32,
) -> LMResult:
    """Solve B independent dense least-squares problems ``min_x 0.5 sum rho(|w r(x)|^2)`` at once.

    Per problem, and with Ceres's defaults and definitions: the step solves
    ``(J^T J + D / radius) dx = -J^T r`` with ``D = diag(J^T J)`` clamped to
    ``[min_diagonal, max_diagonal]``; ``q = (cost - new_cost) / model_decrease``; the step is
    taken if ``q > min_relative_decrease``, and then ``radius /= max(1/3, 1 - (2q - 1)^3)``
    (Nielsen), else ``radius /= decrease_factor; decrease_factor *= 2``. A problem stops on:
    ``|cost - new_cost| <= function_tolerance * cost``; ``max|J^T r| <= gradient_tolerance``;
    ``|dx| <= parameter_tolerance * (|x| + parameter_tolerance)``; ``radius <= min_trust_region_radius``;
    or ``max_iterations``. On the first and third the candidate is kept unless it raises the cost.

    Robust losses (``"huber"``, ``"cauchy"``, Ceres's ``rho`` with ``loss_scale`` as ``a``)
    apply to the squared norm of each block of ``residual_block_size`` consecutive residuals
    and are solved by iteratively reweighted least squares: rows scaled by ``sqrt(rho')``.

    Args:
        residual_fn: ``residual_fn(x) -> (r, J)`` with ``x (K, P)``, residuals ``r (K, M)`` and
            Jacobian ``J = dr/dx (K, M, P)``; with ``indexed=True`` it is called as
            ``residual_fn(x, index)`` with only the problems still running, ``index`` the
            int64 ``(K,)`` positions of those rows in the batch. Non-finite residuals (where
            not masked) reject a step.
        x0: starting points, shape ``(B, P)``, float32 or float64; any device.
        weights: per-residual weights multiplying ``r``, shape ``(B, M)``; zero drops a residual.
        mask: boolean ``(B, M)``, false drops a residual (padding of ragged problems).
        loss: ``"trivial"``, ``"huber"`` or ``"cauchy"``.
        loss_scale: the loss's scale ``a`` in units of the weighted residual.
        residual_block_size: residuals per loss block (2 for image points); divides ``M``.
        update_fn: ``update_fn(x, dx) -> x_new`` for manifolds, ``x + dx`` by default.
        indexed: call ``residual_fn(x, index)`` on the running problems only.
        chunk_size: with ``indexed``, evaluate at most this many problems per call (``None``:
            all at once). Bounds the memory of ``J`` and keeps it in cache; the result is the same.
        skip: boolean ``(B,)``, problems to leave at ``x0`` with status ``SKIPPED``.
        max_iterations: iterations per problem, accepted or not.
        function_tolerance, gradient_tolerance, parameter_tolerance: the tests above.
        initial_trust_region_radius, max_trust_region_radius, min_trust_region_radius,
            min_relative_decrease, min_diagonal, max_diagonal: as in Ceres.

    Returns:
        ``LMResult`` with ``x (B, P)``, ``initial_cost (B,)``, ``final_cost (B,)``,
        ``iterations (B,)`` and ``status (B,)``. Problems with fewer kept residuals than
        parameters get ``TOO_FEW_RESIDUALS``, a non-finite cost at ``x0``
        ``NUMERICAL_FAILURE``; neither is changed.

    Example:
        >>> import torch
        >>> from torch_imgeom.refine import levenberg_marquardt
        >>> targets = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)
        >>> def residual_fn(x):  # r = x^2 - targets, J = diag(2x)
        ...     return x * x - targets, torch.diag_embed(2.0 * x)
        >>> result = levenberg_marquardt(residual_fn, torch.ones(2, 2, dtype=torch.float64))
        >>> torch.allclose(result.x, targets.sqrt()), result.status_names()
        (True, ['GRADIENT_TOLERANCE', 'GRADIENT_TOLERANCE'])
    """
    fn = "levenberg_marquardt"
    check_tensor(fn, "x0", x0)
    check_trailing(fn, "x0", x0, (None,), ("P",))
    if x0.dim() != 2:
        raise ValueError(f"{fn}: argument 'x0' must have shape (B, P), got {tuple(x0.shape)}")
    if loss not in _LOSSES:
        raise ValueError(f"{fn}: 'loss' must be one of {_LOSSES}, got {loss!r}")
    _check_options(
        loss_scale=loss_scale,
        function_tolerance=function_tolerance,
        gradient_tolerance=gradient_tolerance,
        parameter_tolerance=parameter_tolerance,
        initial_trust_region_radius=initial_trust_region_radius,
        max_trust_region_radius=max_trust_region_radius,
        min_trust_region_radius=min_trust_region_radius,
        min_relative_decrease=min_relative_decrease,
        min_diagonal=min_diagonal,
        max_diagonal=max_diagonal,
    )
    if not isinstance(max_iterations, int) or max_iterations < 0:
        raise ValueError(f"{fn}: 'max_iterations' must be a nonnegative int, got {max_iterations!r}")
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"{fn}: 'chunk_size' must be a positive int or None, got {chunk_size!r}")
    if not isinstance(residual_block_size, int) or residual_block_size < 1:
        raise ValueError(f"{fn}: 'residual_block_size' must be a positive int, got {residual_block_size!r}")
    B, P = x0.shape
    dtype, device = x0.dtype, x0.device
    keep = _keep_weights(fn, B, weights, mask, x0)
    has_dropped = keep is not None and bool((keep == 0).any())
    if skip is not None and (
        not isinstance(skip, torch.Tensor) or skip.dtype != torch.bool or tuple(skip.shape) != (B,)
    ):
        got = f"{tuple(skip.shape)} {skip.dtype}" if isinstance(skip, torch.Tensor) else type(skip).__name__
        raise ValueError(f"{fn}: argument 'skip' must be a bool tensor of shape ({B},), got {got}")
    update = update_fn if update_fn is not None else torch.add
    all_index = torch.arange(B, device=device)

    shapes: dict[str, int] = {}

    def evaluate(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(cost, J^T J, J^T r) of the weighted, reweighted problems ``index`` at ``x``, chunk by chunk."""
        if not indexed or chunk_size is None or index.numel() <= chunk_size:
            return evaluate_chunk(x, index)
        starts = range(0, index.numel(), chunk_size)
        parts = [evaluate_chunk(x[i : i + chunk_size], index[i : i + chunk_size]) for i in starts]
        cost, JtJ, Jtr = (torch.cat(items) for items in zip(*parts, strict=True))
        return cost, JtJ, Jtr

    def evaluate_chunk(x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if indexed:
            r, J = residual_fn(x, index)
        else:
            full = x0.detach().clone()
            full[index] = x
            r, J = residual_fn(full)
            r, J = r[index], J[index]
        _check_residuals(fn, r, J, x.shape[0], P, shapes, residual_block_size)
        # Each row of J is scaled once, by its weight times sqrt(rho') (IRLS).
        row_scale = None
        if keep is not None:
            w = _take(keep, index, B)
            if has_dropped:
                # Dropped residuals may be nan (padding): zero them, do not multiply.
                r = torch.where(w == 0, 0.0, r)
            r = r * w
            row_scale = w
        if loss == "trivial":
            cost = 0.5 * (r * r).sum(-1)
        else:
            squares = r * r
            # Strided slices: much faster than a sum over a trailing dim of size 2.
            block_sq = squares[:, 0::residual_block_size]
            for j in range(1, residual_block_size):
                block_sq = block_sq + squares[:, j::residual_block_size]
            rho, drho = _robust(loss, loss_scale, block_sq)
            cost = 0.5 * rho.sum(-1)
            root = torch.sqrt(drho).unsqueeze(-1).expand(-1, -1, residual_block_size).reshape(r.shape)
            r = r * root
            row_scale = root if row_scale is None else row_scale * root
        if row_scale is not None:
            J = J * row_scale.unsqueeze(-1)
            if has_dropped:
                J = torch.where((w == 0).unsqueeze(-1), 0.0, J)
        Jt = J.transpose(-1, -2)
        return cost, Jt @ J, (Jt @ r.unsqueeze(-1)).squeeze(-1)

    with torch.no_grad():
        x = x0.detach().clone()
        status = torch.zeros(B, dtype=torch.int64, device=device)
        iterations = torch.zeros(B, dtype=torch.int64, device=device)
        cost, JtJ, grad = evaluate(x, all_index)
        initial_cost = cost.clone()
        kept = (keep != 0).sum(-1) if keep is not None else torch.full((B,), shapes["M"], device=device)
        status[kept < P] = Status.TOO_FEW_RESIDUALS
        status[(status == Status.RUNNING) & ~torch.isfinite(cost)] = Status.NUMERICAL_FAILURE
        if skip is not None:
            status[skip] = Status.SKIPPED
        running = status == Status.RUNNING
        status[running & (grad.abs().amax(-1) <= gradient_tolerance)] = Status.GRADIENT_TOLERANCE
        radius = torch.full((B,), float(initial_trust_region_radius), dtype=dtype, device=device)
        decrease_factor = torch.full((B,), 2.0, dtype=dtype, device=device)

        for _ in range(max_iterations):
            index = (status == Status.RUNNING).nonzero().squeeze(-1)
            if index.numel() == 0:
                break
            x_i, cost_i, A, g = x[index], cost[index], JtJ[index], grad[index]
            diag = A.diagonal(dim1=-2, dim2=-1).clamp(min_diagonal, max_diagonal)
            damped = A + torch.diag_embed(diag / radius[index].unsqueeze(-1))
            chol, info = torch.linalg.cholesky_ex(damped)
            step = torch.cholesky_solve(-g.unsqueeze(-1), chol).squeeze(-1)
            valid = (info == 0) & torch.isfinite(step).all(-1)
            step = torch.where(valid.unsqueeze(-1), step, 0.0)

            candidate = update(x_i, step)
            new_cost, new_A, new_g = evaluate(candidate, index)
            new_cost = torch.where(valid & torch.isfinite(new_cost), new_cost, torch.inf)
            model_decrease = -((g * step).sum(-1) + 0.5 * (step * (A @ step.unsqueeze(-1)).squeeze(-1)).sum(-1))
            decrease = cost_i - new_cost
            quality = decrease / model_decrease
            success = valid & (model_decrease > 0) & (quality > min_relative_decrease)
            small_step = valid & (
                torch.linalg.vector_norm(step, dim=-1)
                <= parameter_tolerance * (torch.linalg.vector_norm(x_i, dim=-1) + parameter_tolerance)
            )
            small_change = torch.isfinite(new_cost) & (decrease.abs() <= function_tolerance * cost_i)
            accept = success | ((small_step | small_change) & (new_cost <= cost_i))

            r_i, f_i = radius[index], decrease_factor[index]
            grown = r_i / torch.clamp(1.0 - (2.0 * quality - 1.0) ** 3, min=1.0 / 3.0)
            radius[index] = torch.where(success, grown.clamp(max=max_trust_region_radius), r_i / f_i)
            decrease_factor[index] = torch.where(success, torch.full_like(f_i, 2.0), 2.0 * f_i)

            a = accept.unsqueeze(-1)
            x[index] = torch.where(a, candidate, x_i)
            cost[index] = torch.where(accept, new_cost, cost_i)
            JtJ[index] = torch.where(a.unsqueeze(-1), new_A, A)
            grad[index] = torch.where(a, new_g, g)
            iterations[index] += 1

            new_status = torch.zeros_like(index)
            done_iter = iterations[index] >= max_iterations
            small_grad = accept & (grad[index].abs().amax(-1) <= gradient_tolerance)
            # Last rule first: the earliest test that holds wins, in Ceres's order.
            for hit, code in (
                (done_iter, Status.MAX_ITERATIONS),
                (radius[index] <= min_trust_region_radius, Status.MIN_TRUST_REGION_RADIUS),
                (small_grad, Status.GRADIENT_TOLERANCE),
                (small_change, Status.FUNCTION_TOLERANCE),
                (small_step, Status.PARAMETER_TOLERANCE),
            ):
                new_status = torch.where(hit, int(code), new_status)
            status[index] = new_status

        status[status == Status.RUNNING] = Status.MAX_ITERATIONS
    return LMResult(x=x, initial_cost=initial_cost, final_cost=cost, iterations=iterations, status=status)


def _take(values: torch.Tensor, index: torch.Tensor, B: int) -> torch.Tensor:
    """``values[index]`` for sorted unique ``index``; a view, not a copy, when it is a range."""
    n = index.numel()
    if n == B:
        return values
    first = int(index[0]) if n else 0
    if n and int(index[-1]) - first + 1 == n:
        return values[first : first + n]
    return values[index]


def _keep_weights(
    fn: str, B: int, weights: torch.Tensor | None, mask: torch.Tensor | None, like: torch.Tensor
) -> torch.Tensor | None:
    """One ``(B, M)`` weight tensor from ``weights`` and ``mask`` (None when neither is given)."""
    keep = None
    if weights is not None:
        check_tensor(fn, "weights", weights)
        check_same_dtype_device(fn, {"x0": like, "weights": weights})
        if weights.dim() != 2 or weights.shape[0] != B:
            raise ValueError(f"{fn}: argument 'weights' must have shape ({B}, M), got {tuple(weights.shape)}")
        keep = weights
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
            got = mask.dtype if isinstance(mask, torch.Tensor) else type(mask).__name__
            raise TypeError(f"{fn}: argument 'mask' must be a torch.bool tensor, got {got}")
        if mask.dim() != 2 or mask.shape[0] != B or (keep is not None and mask.shape != keep.shape):
            want = f"({B}, M)" if keep is None else str(tuple(keep.shape))
            raise ValueError(f"{fn}: argument 'mask' must have shape {want}, got {tuple(mask.shape)}")
        mask_w = mask.to(device=like.device, dtype=like.dtype)
        keep = mask_w if keep is None else keep * mask_w
    return keep


def _check_residuals(
    fn: str, r: torch.Tensor, J: torch.Tensor, K: int, P: int, shapes: dict[str, int], block: int
) -> None:
    """The residual function returned (K, M) and (K, M, P), with one M throughout."""
    if not (isinstance(r, torch.Tensor) and isinstance(J, torch.Tensor)):
        raise TypeError(f"{fn}: residual_fn must return two tensors (r, J), got {type(r).__name__}, {type(J).__name__}")
    M = shapes.setdefault("M", r.shape[-1] if r.dim() == 2 else -1)
    if r.dim() != 2 or r.shape != (K, M):
        raise ValueError(f"{fn}: residual_fn returned residuals of shape {tuple(r.shape)}, expected ({K}, {M})")
    if J.shape != (K, M, P):
        raise ValueError(f"{fn}: residual_fn returned a Jacobian of shape {tuple(J.shape)}, expected ({K}, {M}, {P})")
    if M % block:
        raise ValueError(f"{fn}: residual_block_size {block} does not divide the number of residuals {M}")


# --- poses (seed section 7) ----------------------------------------------------------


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


# --- homographies (seed sections 2 and 8) --------------------------------------------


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
    loss_scale: float = 1.0,
    **options: Any,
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
        loss_scale: the loss's scale, in the units of ``x2``.
        **options: further keyword options of ``levenberg_marquardt``.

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
    check_tensor(fn, "H", H)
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
    x1_h = torch.cat([x1, torch.ones_like(x1[..., :1])], dim=-1)

    def residuals(v: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, J_h = jacobians.deparameterize_homogeneous(v)
        mapped, J_H, _ = jacobians.apply_homography(h.reshape(-1, 1, 3, 3), _take(x1_h, index, B))
        return (mapped - _take(x2, index, B)).flatten(1), (J_H @ J_h.unsqueeze(1)).flatten(1, 2)

    result = levenberg_marquardt(
        residuals,
        parameterize_homogeneous(H.detach().reshape(B, 9)),
        weights=None if weights is None else weights.repeat_interleave(2, dim=-1),
        mask=None if mask is None else mask.repeat_interleave(2, dim=-1),
        loss=loss,
        loss_scale=loss_scale,
        residual_block_size=2,
        update_fn=lambda v, dv: normalize_homogeneous_parameter(v + dv),
        indexed=True,
        **options,
    )
    return HomographyResult(**vars(result), H=deparameterize_homogeneous(result.x).reshape(B, 3, 3))
