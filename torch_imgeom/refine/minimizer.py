"""The batched small-problem solver: B independent dense least-squares problems at once.

``levenberg_marquardt`` is Ceres Solver's ``TrustRegionMinimizer`` with its
``LevenbergMarquardtStrategy`` (``torch_imgeom.lm``), run on a batch: every problem has its
own trust region, its own convergence tests and its own status, and a problem that has
stopped is no longer touched. Its loop reads as the named steps of Ceres's minimizer:
compute the step, evaluate the candidate, judge it, update the trust region, move, test
for convergence. See ``docs/refine.md`` for the exact algorithm.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from .._checks import check_bool, check_callable, check_same_dtype_device, check_tensor, check_trailing
from ..lm import BUNDLE_ADJUSTMENT_ONLY, CONVERGED, LevenbergMarquardtStrategy, Loss, SolverOptions, Status
from ..lm.implicit import CostModel, differentiable_solution, wants_gradient

ResidualFn = Callable[..., tuple[torch.Tensor, torch.Tensor]]
UpdateFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class LMResult:
    """Per-problem outcome of ``levenberg_marquardt``.

    Attributes:
        x: solutions, shape ``(B, P)``.
        initial_cost: ``0.5 * sum rho(|w r|^2)`` at ``x0``, shape ``(B,)`` (Ceres's cost).
        final_cost: the same at ``x``, shape ``(B,)``.
        iterations: iterations taken (accepted and rejected steps), shape ``(B,)``, int64.
        status: ``Status`` codes, shape ``(B,)``, int64.
        gradient_exact: bool ``(B,)`` when the results carry gradients (``backward`` implicit
            or gauss_newton, an input requiring grad): true where the implicit gradient is
            exact (converged, Hessian positive definite, Newton step within the parameter
            tolerance; always false for gauss_newton). None otherwise.
    """

    x: torch.Tensor
    initial_cost: torch.Tensor
    final_cost: torch.Tensor
    iterations: torch.Tensor
    status: torch.Tensor
    gradient_exact: torch.Tensor | None = None
    #: ``(x, index) -> J~^T J~`` at the solver's coordinates (the forward's matrix).
    _gauss_newton: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = field(
        default=None, repr=False, compare=False
    )

    @property
    def converged(self) -> torch.Tensor:
        """Boolean ``(B,)``: the problem stopped on a convergence test."""
        return torch.isin(self.status, torch.tensor([int(s) for s in CONVERGED], device=self.status.device))

    def status_names(self) -> list[str]:
        """The status of each problem as a name, e.g. ``'FUNCTION_TOLERANCE'``."""
        return [Status(int(s)).name for s in self.status.tolist()]

    def __getstate__(self) -> dict[str, object]:
        # The problems' evaluator (for covariance()) may hold the user's local functions: it
        # does not travel; an unpickled result's covariance() says so.
        return {**self.__dict__, "_gauss_newton": None}

    def covariance(self) -> torch.Tensor:
        """The covariance of each solution, ``(J~^T J~)^-1`` at ``x``, shape ``(B, P, P)``.

        Ceres's ``Covariance`` convention: ``J~`` is the Jacobian of the weighted residuals
        with the robust loss's correction applied (rows scaled by ``sqrt(rho')``: Ceres's
        corrector for these losses), evaluated at the solution; no scaling by the residual
        variance. Coordinates are the solver's own (``refine_pose``: ``[omega, t]``;
        ``refine_homography``: the 8 sphere parameters). Not differentiable. A problem whose
        ``J~^T J~`` is not positive definite (rank deficient, non-finite) gets nan.
        """
        if self._gauss_newton is None:
            raise RuntimeError(
                "covariance: this result holds no way to evaluate its problems (it was pickled, or built by hand): "
                "call covariance() on the solver's own result"
            )
        x = self.x.detach()
        B, P = x.shape
        out = torch.full((B, P, P), torch.nan, dtype=x.dtype, device=x.device)
        with torch.no_grad():
            finite = torch.isfinite(x).all(-1).nonzero().squeeze(-1)
            if finite.numel():
                A = self._gauss_newton(x[finite], finite)
                factor, info = torch.linalg.cholesky_ex(A)
                ok = (info == 0) & torch.isfinite(factor).flatten(1).all(-1)
                eye = torch.eye(P, dtype=x.dtype, device=x.device).expand_as(A)
                inverse = torch.cholesky_solve(eye, factor)
                out[finite] = torch.where(ok[:, None, None], inverse, torch.nan)
        return out


@dataclass
class Linearization:
    """Cost, ``J^T J`` and ``J^T r`` of the (weighted, reweighted) problems at a point."""

    cost: torch.Tensor  # (K,)
    JtJ: torch.Tensor  # (K, P, P)
    gradient: torch.Tensor  # (K, P)

    @property
    def finite(self) -> torch.Tensor:
        """Where cost, J^T J and gradient are all finite: a point the solver can linearize at."""
        return (
            torch.isfinite(self.cost)
            & torch.isfinite(self.gradient).all(-1)
            & torch.isfinite(self.JtJ).flatten(1).all(-1)
        )


def check_chunk_size(fn: str, chunk_size: object) -> None:
    """``chunk_size``: a positive int or None (evaluate the whole batch at once)."""
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"{fn}: 'chunk_size' must be a positive int or None, got {chunk_size!r}")


def levenberg_marquardt(
    residual_fn: ResidualFn,
    x0: torch.Tensor,
    *,
    params: Sequence[torch.Tensor] = (),
    weights: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    loss: str = "trivial",
    loss_scale: float | torch.Tensor = 1.0,
    residual_block_size: int = 1,
    update_fn: UpdateFn | None = None,
    indexed: bool = False,
    chunk_size: int | None = 512,
    skip: torch.Tensor | None = None,
    options: SolverOptions | None = None,
    **overrides: Any,
) -> LMResult:
    """Solve B independent dense least-squares problems ``min_x 0.5 sum rho(|w r(x)|^2)`` at once.

    Per problem, and with Ceres's defaults and definitions: the step solves
    ``(J^T J + D^2) dx = -J^T r`` with ``D^2 = clamp(diag(J^T J), min_diagonal, max_diagonal) /
    radius``; ``q = (cost - new_cost) / model_decrease``; the step is taken if
    ``q > min_relative_decrease``, and then ``radius /= max(1/3, 1 - (2q - 1)^3)`` (Nielsen),
    else ``radius /= decrease_factor; decrease_factor *= 2``. A problem stops on:
    ``|cost - new_cost| <= function_tolerance * cost``; ``max|J^T r| <= gradient_tolerance``;
    ``|dx| <= parameter_tolerance * (|x| + parameter_tolerance)``; ``radius <= min_trust_region_radius``;
    or ``max_iterations``. On the first and third the candidate is kept unless it raises the cost.

    A point where the cost, ``J`` or the gradient is not finite cannot be linearized: at ``x0``
    that is ``NUMERICAL_FAILURE`` at once; a candidate there is a rejected step, and a trust
    region that shrinks to nothing on such candidates is ``NUMERICAL_FAILURE``, never a
    convergence.

    Robust losses (``"huber"``, ``"cauchy"``, Ceres's ``rho`` with ``loss_scale`` as ``a``)
    apply to the squared norm of each block of ``residual_block_size`` consecutive residuals
    and are solved by iteratively reweighted least squares: rows scaled by ``sqrt(rho')``
    (Ceres's corrector, exactly, for these losses).

    Gradients (``docs/differentiable_solvers.md``): ``x``, ``initial_cost`` and ``final_cost``
    are differentiable in ``params``, ``weights`` and a tensor ``loss_scale``. With
    ``backward="implicit"`` (the default) by the implicit function theorem with the full
    Hessian, exact at a converged solution (``gradient_exact``); ``"gauss_newton"`` puts
    ``J^T J`` in place of the Hessian (an approximation); ``"unroll"`` differentiates the
    iterations by autograd (``residual_fn``'s ``J`` must then be differentiable too);
    ``"none"`` detaches every result. The residuals are differentiated by autograd, so
    ``residual_fn`` must compute ``r`` with differentiable torch operations; a tensor that
    requires grad and reaches ``r`` without being named in ``params`` raises a ValueError
    (the solver never cuts the graph silently). ``x0`` gets a zero gradient (implicit). With the
    implicit gradient attached, a converged ``x`` is the solver's polished by one Newton step on
    the full Hessian (and ``final_cost`` re-evaluated there) where that is regular and does not
    raise the cost: the point the gradient is exact for, closer to the minimum than the
    tolerances alone make it.

    Args:
        residual_fn: ``residual_fn(x) -> (r, J)`` with ``x (K, P)``, residuals ``r (K, M)`` and
            Jacobian ``J = dr/dx (K, M, P)``; with ``indexed=True`` it is called as
            ``residual_fn(x, index)`` with only the problems still running, ``index`` the
            int64 ``(K,)`` positions of those rows in the batch. Non-finite residuals (where
            not masked) reject a step.
        x0: starting points, shape ``(B, P)``, float32 or float64; any device.
        params: the tensors ``residual_fn`` depends on whose gradients the solution carries
            (any shapes; those that do not require grad are ignored).
        weights: per-residual weights multiplying ``r``, shape ``(B, M)``; zero drops a residual.
        mask: boolean ``(B, M)``, false drops a residual (padding of ragged problems).
        loss: ``"trivial"``, ``"huber"`` or ``"cauchy"``.
        loss_scale: the loss's scale ``a`` in units of the weighted residual: a positive
            finite number, or a 0-dim tensor (differentiable).
        residual_block_size: residuals per loss block (2 for image points); divides ``M``.
        update_fn: ``update_fn(x, dx) -> x_new`` for manifolds, ``x + dx`` by default.
        indexed: call ``residual_fn(x, index)`` on the running problems only.
        chunk_size: with ``indexed``, evaluate at most this many problems per call (``None``:
            all at once). Bounds the memory of ``J`` and keeps it in cache; the result is the same.
        skip: boolean ``(B,)``, problems to leave at ``x0`` with status ``SKIPPED``.
        options: a ``torch_imgeom.lm.SolverOptions`` (Ceres's defaults when None); the
            bundle-adjustment-only fields (``jacobi_scaling``, the linear solver's) are not used.
        **overrides: ``SolverOptions`` fields overriding ``options``: ``max_iterations``,
            ``function_tolerance``, ``gradient_tolerance``, ``parameter_tolerance``,
            ``initial_trust_region_radius``, ``max_trust_region_radius``,
            ``min_trust_region_radius``, ``min_relative_decrease``, ``min_diagonal``,
            ``max_diagonal`` (as in Ceres) and ``backward``.

    Returns:
        ``LMResult`` with ``x (B, P)``, ``initial_cost (B,)``, ``final_cost (B,)``,
        ``iterations (B,)``, ``status (B,)`` and ``gradient_exact (B,)`` (None without
        gradients). Problems with fewer kept residuals than parameters get
        ``TOO_FEW_RESIDUALS``, a non-finite cost, Jacobian or gradient at ``x0``
        ``NUMERICAL_FAILURE``; neither is changed (and their ``x`` gets a zero gradient).

    Example:
        >>> import torch
        >>> from torch_imgeom.refine import levenberg_marquardt
        >>> targets = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64, requires_grad=True)
        >>> def residual_fn(x):  # r = x^2 - targets, J = diag(2x)
        ...     return x * x - targets, torch.diag_embed(2.0 * x)
        >>> result = levenberg_marquardt(residual_fn, torch.ones(2, 2, dtype=torch.float64), params=[targets])
        >>> torch.allclose(result.x, targets.sqrt()), result.status_names()
        (True, ['GRADIENT_TOLERANCE', 'GRADIENT_TOLERANCE'])
        >>> result.x.sum().backward()  # d sqrt(t) / dt = 1 / (2 sqrt(t))
        >>> torch.allclose(targets.grad, 0.5 / targets.detach().sqrt())
        True
    """
    fn = "levenberg_marquardt"
    check_callable(fn, "residual_fn", residual_fn)
    check_callable(fn, "update_fn", update_fn, optional=True)
    check_bool(fn, "indexed", indexed)
    check_solver_dtype(fn, "x0", x0)
    check_trailing(fn, "x0", x0, (None,), ("P",))
    if x0.dim() != 2 or x0.shape[1] < 1:
        raise ValueError(f"{fn}: argument 'x0' must have shape (B, P) with P >= 1, got {tuple(x0.shape)}")
    settings = SolverOptions.merged(fn, options, overrides, BATCHED_OPTIONS)
    robust, scale = Loss.from_arguments(fn, loss, loss_scale)
    robust.check_range(fn, x0.dtype)
    check_chunk_size(fn, chunk_size)
    if isinstance(residual_block_size, bool) or not isinstance(residual_block_size, int) or residual_block_size < 1:
        raise ValueError(f"{fn}: 'residual_block_size' must be a positive int, got {residual_block_size!r}")
    named = check_params(fn, params)
    B = x0.shape[0]
    if skip is not None and (
        not isinstance(skip, torch.Tensor) or skip.dtype != torch.bool or tuple(skip.shape) != (B,)
    ):
        got = f"{tuple(skip.shape)} {skip.dtype}" if isinstance(skip, torch.Tensor) else type(skip).__name__
        raise ValueError(f"{fn}: argument 'skip' must be a bool tensor of shape ({B},), got {got}")
    keep = _keep_weights(fn, B, weights, mask, x0)
    differentiable = (*named, *([weights] if weights is not None else []), *([scale] if scale is not None else []))
    grad_wanted = wants_gradient(settings.backward, (x0, *differentiable))
    problems = _Problems(fn, residual_fn, x0, keep, robust, residual_block_size, indexed, chunk_size, scale=scale)
    # The first evaluation runs with grad when the caller's grad mode is on, to find tensors
    # that reach r and require grad without being named (a cut the user would not see).
    problems.check_graph = (*named, x0) if torch.is_grad_enabled() and settings.backward != "none" else None
    update = update_fn if update_fn is not None else torch.add

    def gauss_newton(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return problems.evaluate(x, index).JtJ

    if settings.backward == "unroll" and grad_wanted:
        with torch.enable_grad():
            result = _Minimizer(problems, update, settings, skip, unroll=True).run()
        result._gauss_newton = gauss_newton
        # The derivative of the iterations, not of the minimizer: never reported exact.
        result.gradient_exact = torch.zeros(B, dtype=torch.bool, device=x0.device)
        return result
    with torch.no_grad():
        result = _Minimizer(problems, update, settings, skip).run()
    result._gauss_newton = gauss_newton
    if not grad_wanted:
        return result

    def residuals(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        if indexed:
            return residual_fn(x, index)[0]
        full = result.x.detach().index_put((index,), x)
        return residual_fn(full)[0][index]

    attach_gradient(
        fn, result, CostModel(residuals, keep, robust, scale, residual_block_size, differentiable), x0, settings
    )
    return result


def attach_gradient(fn: str, result: LMResult, model: CostModel, x0: torch.Tensor, settings: SolverOptions) -> None:
    """Give ``result``'s solution and costs the ``settings.backward`` gradient of ``model``'s data."""
    assert result._gauss_newton is not None
    solution = differentiable_solution(
        fn,
        settings.backward,
        model,
        result._gauss_newton,
        result.x,
        x0,
        result.initial_cost,
        result.final_cost,
        result.status,
        settings,
    )
    result.x, result.initial_cost, result.final_cost = solution.x, solution.initial_cost, solution.final_cost
    result.gradient_exact = solution.gradient_exact


class DroppedPoints:
    """Per-point data ``(B, N, k)`` of the problems ``index`` with each dropped point (weight or
    mask 0) replaced by its problem's first kept point, a constant: a dropped point may hold
    anything, nan included, and a nan Jacobian times a zero weight would still make a nan
    derivative. Its residuals keep their zero weight, so its gradient is exactly 0."""

    def __init__(self, keep: torch.Tensor | None) -> None:
        self.dropped = None if keep is None or not bool((keep == 0).any()) else keep.detach() == 0
        self.first = None if self.dropped is None else (~self.dropped).to(torch.uint8).argmax(-1)

    def take(self, index: torch.Tensor, *tensors: torch.Tensor) -> list[torch.Tensor]:
        B = tensors[0].shape[0]
        rows = [_take(t, index, B) for t in tensors]
        if self.dropped is None or self.first is None:
            return rows
        d = _take(self.dropped, index, B).unsqueeze(-1)
        k, f = torch.arange(index.numel(), device=d.device), _take(self.first, index, B)
        return [torch.where(d, r.detach()[k, f].unsqueeze(1), r) for r in rows]


#: The ``SolverOptions`` fields the batched solver reads.
BATCHED_OPTIONS = tuple(name for name in SolverOptions.names() if name not in BUNDLE_ADJUSTMENT_ONLY)


#: The dtypes the solvers run: their Cholesky factorizations and tolerances need float32 at least.
SOLVER_DTYPES = (torch.float32, torch.float64)


def check_solver_dtype(fn: str, name: str, x: object) -> torch.Tensor:
    """A tensor the solvers can run: float32 or float64 (float16 and bfloat16 are rejected here,
    not deep inside a factorization)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{fn}: argument '{name}' must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype not in SOLVER_DTYPES:
        raise TypeError(f"{fn}: argument '{name}' must be float32 or float64 (the solvers' dtypes), got {x.dtype}")
    return x


def check_params(fn: str, params: object) -> tuple[torch.Tensor, ...]:
    """``params``: a sequence of floating tensors; the tuple of them."""
    if isinstance(params, torch.Tensor) or not isinstance(params, Sequence | tuple | list):
        raise TypeError(f"{fn}: argument 'params' must be a sequence of tensors, got {type(params).__name__}")
    for i, p in enumerate(params):
        check_tensor(fn, f"params[{i}]", p)
    return tuple(params)


def unnamed_inputs(output: torch.Tensor, named: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """The leaves requiring grad that ``output``'s graph reaches other than through ``named``."""
    stops = {id(t.grad_fn) for t in named if t.grad_fn is not None}
    named_leaves = {id(t) for t in named}
    found: list[torch.Tensor] = []
    seen: set[int] = set()
    stack = [output.grad_fn]
    while stack:
        node = stack.pop()
        if node is None or id(node) in seen or id(node) in stops:
            continue
        seen.add(id(node))
        variable = getattr(node, "variable", None)  # AccumulateGrad: a leaf
        if variable is not None:
            if id(variable) not in named_leaves:
                found.append(variable)
            continue
        stack.extend(next_node for next_node, _ in node.next_functions)
    return found


class _Problems:
    """The B problems: evaluation of the weighted, reweighted cost and normal equations."""

    def __init__(
        self,
        fn: str,
        residual_fn: ResidualFn,
        x0: torch.Tensor,
        keep: torch.Tensor | None,
        loss: Loss,
        block: int,
        indexed: bool,
        chunk_size: int | None,
        scale: torch.Tensor | None = None,
    ) -> None:
        self.fn, self.residual_fn, self.x0, self.keep, self.loss = fn, residual_fn, x0, keep, loss
        self.block, self.indexed, self.chunk_size, self.scale = block, indexed, chunk_size, scale
        #: Tensors named differentiable: the next evaluation checks that no other tensor
        #: requiring grad reaches the residuals (then it is cleared).
        self.check_graph: tuple[torch.Tensor, ...] | None = None
        self.B, self.P = x0.shape
        self.has_dropped = keep is not None and bool((keep == 0).any())
        self.shapes: dict[str, int] = {}

    def kept_residuals(self) -> torch.Tensor:
        """Residuals per problem that count, ``(B,)`` (after the first evaluation)."""
        if self.keep is not None:
            return (self.keep != 0).sum(-1)
        return torch.full((self.B,), self.shapes["M"], device=self.x0.device)

    def evaluate(self, x: torch.Tensor, index: torch.Tensor) -> Linearization:
        """The problems ``index`` at ``x``, chunk by chunk."""
        if not self.indexed or self.chunk_size is None or index.numel() <= self.chunk_size:
            return self._evaluate_chunk(x, index)
        size = self.chunk_size
        parts = [self._evaluate_chunk(x[i : i + size], index[i : i + size]) for i in range(0, index.numel(), size)]
        return Linearization(
            *(torch.cat(items) for items in zip(*((p.cost, p.JtJ, p.gradient) for p in parts), strict=True))
        )

    def _call(self, x: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.indexed:
            out = self.residual_fn(x, index)
            if not (isinstance(out, tuple) and len(out) == 2):
                raise TypeError(f"{self.fn}: residual_fn must return a tuple (r, J), got {type(out).__name__}")
            return out
        full = self.x0.detach().clone()
        full[index] = x
        out = self.residual_fn(full)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise TypeError(f"{self.fn}: residual_fn must return a tuple (r, J), got {type(out).__name__}")
        r, J = out
        # Called with the whole batch, it must answer for the whole batch (more rows were cut silently).
        _check_residuals(self.fn, r, J, self.B, self.P, self.shapes, self.block, self.x0.dtype)
        return r[index], J[index]

    def _evaluate_chunk(self, x: torch.Tensor, index: torch.Tensor) -> Linearization:
        if self.check_graph is None:
            r, J = self._call(x, index)
        else:
            named, self.check_graph = self.check_graph, None
            with torch.enable_grad():
                r, J = self._call(x, index)
            if isinstance(r, torch.Tensor) and r.requires_grad:
                unnamed = unnamed_inputs(r, named)
                if unnamed:
                    t = unnamed[0]
                    raise ValueError(
                        f"{self.fn}: residual_fn's residuals depend on a tensor that requires grad but is not in "
                        f"'params' (shape {tuple(t.shape)}, {t.dtype}): name it in params=[...] for the solution "
                        "to carry its gradient, or pass backward='none' to detach explicitly"
                    )
        _check_residuals(self.fn, r, J, x.shape[0], self.P, self.shapes, self.block, self.x0.dtype)
        if self.keep is not None and self.keep.shape[-1] != r.shape[-1]:
            raise ValueError(
                f"{self.fn}: arguments 'weights' and 'mask' must have shape ({self.B}, {r.shape[-1]}) for the "
                f"{r.shape[-1]} residuals residual_fn returns, got {tuple(self.keep.shape)}"
            )
        # Each row of J is scaled once, by its weight times sqrt(rho') (IRLS).
        row_scale = None
        w = None
        if self.keep is not None:
            w = _take(self.keep, index, self.B)
            if self.has_dropped:
                # Dropped residuals may be nan (padding): zero them, do not multiply.
                r = torch.where(w == 0, 0.0, r)
            r = r * w
            row_scale = w
        if self.loss.trivial:
            cost = 0.5 * (r * r).sum(-1)
        else:
            squares = r * r
            # Strided slices: much faster than a sum over a trailing dim of size 2.
            block_sq = squares[:, 0 :: self.block]
            for j in range(1, self.block):
                block_sq = block_sq + squares[:, j :: self.block]
            rho, drho = self.loss.rho(block_sq, self.scale)
            cost = 0.5 * rho.sum(-1)
            root = torch.sqrt(drho).unsqueeze(-1).expand(-1, -1, self.block).reshape(r.shape)
            r = r * root
            row_scale = root if row_scale is None else row_scale * root
        if row_scale is not None:
            J = J * row_scale.unsqueeze(-1)
            if self.has_dropped and w is not None:
                J = torch.where((w == 0).unsqueeze(-1), 0.0, J)
        Jt = J.transpose(-1, -2)
        return Linearization(cost, Jt @ J, (Jt @ r.unsqueeze(-1)).squeeze(-1))


class _Minimizer:
    """The trust-region loop over the batch, in Ceres's named steps."""

    def __init__(
        self,
        problems: _Problems,
        update: UpdateFn,
        options: SolverOptions,
        skip: torch.Tensor | None,
        unroll: bool = False,
    ) -> None:
        self.problems, self.update, self.options = problems, update, options
        x0 = problems.x0
        B = problems.B
        # Unrolled (run under autograd), the iterates stay in x0's graph.
        self.x = x0.clone() if unroll else x0.detach().clone()
        self.status = torch.zeros(B, dtype=torch.int64, device=x0.device)
        self.iterations = torch.zeros(B, dtype=torch.int64, device=x0.device)
        self.strategy = LevenbergMarquardtStrategy((B,), options, x0.dtype, x0.device)
        self.skip = skip

    def run(self) -> LMResult:
        self.iteration_zero()
        for _ in range(self.options.max_iterations):
            index = (self.status == Status.RUNNING).nonzero().squeeze(-1)
            if index.numel() == 0:
                break
            self.iterate(index)
        self.status[self.status == Status.RUNNING] = Status.MAX_ITERATIONS
        return LMResult(self.x, self.initial_cost, self.here.cost, self.iterations, self.status)

    def iteration_zero(self) -> None:
        """Evaluate at x0; set the statuses that stop a problem before its first step."""
        B = self.problems.B
        self.here = self.problems.evaluate(self.x, torch.arange(B, device=self.x.device))
        self.initial_cost = self.here.cost.clone()
        status = self.status
        status[self.problems.kept_residuals() < self.problems.P] = Status.TOO_FEW_RESIDUALS
        status[(status == Status.RUNNING) & ~self.here.finite] = Status.NUMERICAL_FAILURE
        if self.skip is not None:
            status[self.skip] = Status.SKIPPED
        running = status == Status.RUNNING
        status[running & (self.here.gradient.abs().amax(-1) <= self.options.gradient_tolerance)] = (
            Status.GRADIENT_TOLERANCE
        )

    def iterate(self, index: torch.Tensor) -> None:
        here = Linearization(self.here.cost[index], self.here.JtJ[index], self.here.gradient[index])
        x = self.x[index]
        step, valid = self.compute_step(here, index)
        candidate = self.update(x, step)
        if not isinstance(candidate, torch.Tensor) or candidate.shape != x.shape or candidate.dtype != x.dtype:
            got = (
                f"{tuple(candidate.shape)} {candidate.dtype}"
                if isinstance(candidate, torch.Tensor)
                else type(candidate)
            )
            raise ValueError(
                f"{self.problems.fn}: update_fn returned {got}, expected {tuple(x.shape)} {x.dtype} like x"
            )
        trial = self.problems.evaluate(candidate, index)
        trial_cost = torch.where(valid & torch.isfinite(trial.cost), trial.cost, torch.inf)
        success, quality, small_step, small_change = self.judge_step(here, x, step, valid, trial_cost)
        accept = success | ((small_step | small_change) & (trial_cost <= here.cost))
        # As in Ceres: a point the step should move to, but whose Jacobian or gradient is not
        # finite, ends the problem (NUMERICAL_FAILURE) where it was.
        broken = accept & ~trial.finite
        accept = accept & ~broken
        # The radius is the algorithm's state, not a function to differentiate (unroll).
        self.strategy.update(success & ~broken, quality.detach(), index)
        self.move(index, accept, candidate, trial)
        self.iterations[index] += 1
        self.check_termination(index, accept, small_step & ~broken, small_change & ~broken, trial_cost, broken)

    def compute_step(self, here: Linearization, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The damped Gauss-Newton step ``(J^T J + D^2) dx = -g``; where it is valid."""
        damping = self.strategy.damping(here.JtJ.diagonal(dim1=-2, dim2=-1), index)
        chol, info = torch.linalg.cholesky_ex(here.JtJ + torch.diag_embed(damping))
        step = torch.cholesky_solve(-here.gradient.unsqueeze(-1), chol).squeeze(-1)
        valid = (info == 0) & torch.isfinite(step).all(-1)
        return torch.where(valid.unsqueeze(-1), step, 0.0), valid

    def judge_step(
        self, here: Linearization, x: torch.Tensor, step: torch.Tensor, valid: torch.Tensor, trial_cost: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(successful, relative decrease, parameter test, function test) of each candidate."""
        o = self.options
        g, A = here.gradient, here.JtJ
        model_decrease = -((g * step).sum(-1) + 0.5 * (step * (A @ step.unsqueeze(-1)).squeeze(-1)).sum(-1))
        decrease = here.cost - trial_cost
        quality = decrease / model_decrease
        success = valid & (model_decrease > 0) & (quality > o.min_relative_decrease)
        finite = torch.isfinite(trial_cost)
        step_norm = torch.linalg.vector_norm(step, dim=-1)
        small_step = (
            valid
            & finite
            & (step_norm <= o.parameter_tolerance * (torch.linalg.vector_norm(x, dim=-1) + o.parameter_tolerance))
        )
        small_change = finite & (decrease.abs() <= o.function_tolerance * here.cost)
        return success, quality, small_step, small_change

    def move(self, index: torch.Tensor, accept: torch.Tensor, candidate: torch.Tensor, trial: Linearization) -> None:
        """Take the accepted candidates (and their linearization); keep the rest."""
        a = accept.unsqueeze(-1)
        # Out of place: under unroll an earlier evaluation may have saved x for its backward.
        self.x = self.x.index_put((index,), torch.where(a, candidate, self.x[index]))
        self.here.cost[index] = torch.where(accept, trial.cost, self.here.cost[index])
        self.here.JtJ[index] = torch.where(a.unsqueeze(-1), trial.JtJ, self.here.JtJ[index])
        self.here.gradient[index] = torch.where(a, trial.gradient, self.here.gradient[index])

    def check_termination(
        self,
        index: torch.Tensor,
        accept: torch.Tensor,
        small_step: torch.Tensor,
        small_change: torch.Tensor,
        trial_cost: torch.Tensor,
        broken: torch.Tensor,
    ) -> None:
        """The earliest of Ceres's tests that holds wins; a numerical failure before all."""
        o = self.options
        small_grad = accept & (self.here.gradient[index].abs().amax(-1) <= o.gradient_tolerance)
        shrunk = self.strategy.radius_too_small(index)
        new_status = torch.zeros_like(index)
        for hit, code in (  # last rule first: the earliest that holds overwrites the others
            (self.iterations[index] >= o.max_iterations, Status.MAX_ITERATIONS),
            (shrunk, Status.MIN_TRUST_REGION_RADIUS),
            # shrunk to nothing on candidates whose cost is not finite: not a convergence
            (shrunk & ~torch.isfinite(trial_cost), Status.NUMERICAL_FAILURE),
            (small_grad, Status.GRADIENT_TOLERANCE),
            (small_change, Status.FUNCTION_TOLERANCE),
            (small_step, Status.PARAMETER_TOLERANCE),
            (broken, Status.NUMERICAL_FAILURE),
        ):
            new_status = torch.where(hit, int(code), new_status)
        self.status[index] = new_status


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
    fn: str, r: torch.Tensor, J: torch.Tensor, K: int, P: int, shapes: dict[str, int], block: int, dtype: torch.dtype
) -> None:
    """The residual function returned (K, M) and (K, M, P) of x0's dtype, with one M throughout."""
    if not (isinstance(r, torch.Tensor) and isinstance(J, torch.Tensor)):
        raise TypeError(f"{fn}: residual_fn must return two tensors (r, J), got {type(r).__name__}, {type(J).__name__}")
    if r.dtype != dtype or J.dtype != dtype:
        raise TypeError(
            f"{fn}: residual_fn returned {r.dtype} residuals and a {J.dtype} Jacobian, expected {dtype} like x0"
        )
    M = shapes.setdefault("M", r.shape[-1] if r.dim() == 2 else -1)
    if r.dim() != 2 or r.shape != (K, M):
        raise ValueError(f"{fn}: residual_fn returned residuals of shape {tuple(r.shape)}, expected ({K}, {M})")
    if J.shape != (K, M, P):
        raise ValueError(f"{fn}: residual_fn returned a Jacobian of shape {tuple(J.shape)}, expected ({K}, {M}, {P})")
    if M % block:
        raise ValueError(f"{fn}: residual_block_size {block} does not divide the number of residuals {M}")
