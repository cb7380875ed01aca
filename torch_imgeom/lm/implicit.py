"""Gradients of least-squares solutions by the implicit function theorem.

At a local minimum ``x*`` of ``F(x, theta) = 0.5 sum_i rho(|w_i r_i(x, theta)|^2)`` the gradient
``g(x*, theta) = dF/dx`` is zero, so ``dx*/dtheta = -H^-1 dg/dtheta`` with ``H = d^2F/dx^2``, the
full Hessian (``J^T J``, the residuals' curvature and the loss's ``rho''`` terms). The backward
of a solve is then a VJP: solve ``H lambda = x_bar`` per problem and take
``theta_bar = -d(lambda . g)/dtheta``, one mixed second derivative, here by autograd through the
residual function. The costs' gradients are ``dF/dtheta`` at the returned point (the envelope
theorem: no solve). See ``docs/differentiable_solvers.md`` for the derivation, the modes and
what a problem that is not at a regular minimum gets.

``differentiable_solution`` is the one place every solver attaches its gradient: the forward
(any solver, any backend) hands it the solution and a ``CostModel`` of its problems.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch.autograd.function import once_differentiable

from .losses import Loss
from .options import SolverOptions
from .status import CONVERGED, Status

#: ``residuals(x, index) -> r``: ``x (K, P)`` the solver's coordinates of the problems
#: ``index (K,)``, ``r (K, M)``; differentiable by autograd in ``x`` and in the data.
Residuals = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

#: ``gauss_newton(x, index) -> J~^T J~ (K, P, P)``: the reweighted Gauss-Newton matrix the
#: forward solves with (``J~`` the rows of ``J`` scaled by ``w sqrt(rho')``).
GaussNewton = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

#: ``hessian(x, index) -> (F (K,), g (K, P), H (K, P, P))``: the cost, its gradient and full Hessian.
Hessian = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]

#: ``pullback(x, index, lam, c_bar) -> [(tensor, cotangent), ...]``: the gradient of
#: ``sum_k (-lam_k . g_k + c_bar_k F_k)`` at ``x`` (``lam (K, P)`` or None, ``c_bar (K,)`` or
#: None) in data tensors, as pairs: each tensor (a datum itself, or a tensor computed from the data
#: such as ``weights * mask``) with its gradient, which the backward pulls back to the data.
Pullback = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None], list[tuple[torch.Tensor, torch.Tensor]]
]


def _rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return values if index.numel() == values.shape[0] else values[index]


@dataclass
class CostModel:
    """The cost of B problems as a differentiable function of their coordinates and data.

    Attributes:
        residuals: the problems' residuals, differentiable in ``x`` and the data.
        keep: per-residual weights ``(B, M)`` (weights times mask), or None; may require grad.
        loss: the robust loss, applied to blocks of ``block`` consecutive residuals.
        scale: the loss scale as a 0-dim tensor when it is differentiable, else None.
        block: residuals per loss block.
        data: every tensor the cost depends on that requires grad (the ``theta`` of the IFT).
    """

    residuals: Residuals
    keep: torch.Tensor | None
    loss: Loss
    scale: torch.Tensor | None
    block: int
    data: tuple[torch.Tensor, ...]
    #: ``Hessian`` in closed form, when the problem has one (``refine_pose``); else the cost,
    #: gradient and Hessian come from autograd (double backward through the residuals).
    hessian: Hessian | None = None
    #: ``Pullback`` in closed form (``refine_pose``); else the backward takes the mixed product
    #: by autograd's double backward through the residuals.
    pullback: Pullback | None = None

    def cost(self, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``0.5 sum rho(|w r|^2)`` of the problems ``index`` at ``x``, shape ``(K,)``."""
        r = self.residuals(x, index)
        if self.keep is not None:
            w = _rows(self.keep, index)
            # A dropped residual may be nan (padding): where, not a product, so that neither
            # the cost nor its derivatives see it.
            r = torch.where(w == 0, 0.0, r) * w
        squares = r * r
        s = squares[:, 0 :: self.block]
        for j in range(1, self.block):
            s = s + squares[:, j :: self.block]
        rho = s if self.loss.trivial else self.loss.rho(s, self.scale)[0]
        return 0.5 * rho.sum(-1)


def _not_differentiable(fn: str) -> ValueError:
    return ValueError(
        f"{fn}: the solution's gradient differentiates the residuals by autograd, but they do not "
        "depend on x through autograd (computed under torch.no_grad, detached, or outside torch); "
        "return differentiable residuals from residual_fn, or pass backward='none' for no gradient"
    )


def gradient_and_hessian(
    fn: str, model: CostModel, x: torch.Tensor, index: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cost ``F (K,)``, ``g = dF/dx (K, P)`` and the full Hessian ``H = d^2F/dx^2 (K, P, P)``:
    the model's closed form, else by double backward (all P rows in one vmapped backward, or one
    per row)."""
    if model.hessian is not None:
        return model.hessian(x.detach(), index)
    P = x.shape[-1]
    with torch.enable_grad():
        leaf = x.detach().requires_grad_(True)
        cost = model.cost(leaf, index)
        if not cost.requires_grad:
            raise _not_differentiable(fn)
        (g,) = torch.autograd.grad(cost.sum(), leaf, create_graph=True)
        if not g.requires_grad:  # the cost is linear in x: H = 0
            return cost.detach(), g.detach(), torch.zeros(*x.shape, P, dtype=x.dtype, device=x.device)
        basis = torch.eye(P, dtype=x.dtype, device=x.device)[:, None, :].expand(P, *x.shape)
        try:  # all P rows in one vmapped backward (2.5x faster than P of them for refine_pose)
            (batched,) = torch.autograd.grad(g, leaf, grad_outputs=basis, is_grads_batched=True, retain_graph=True)
            return cost.detach(), g.detach(), batched.transpose(0, 1)
        except (RuntimeError, NotImplementedError):
            pass  # a residual function without batching rules: one backward per row
        rows = []
        for j in range(P):
            (row,) = torch.autograd.grad(g[:, j].sum(), leaf, retain_graph=j < P - 1, allow_unused=True)
            rows.append(torch.zeros_like(x) if row is None else row)
    return cost.detach(), g.detach(), torch.stack(rows, dim=-2)


@dataclass
class _State:
    """What the backward needs: the problems it differentiates and their factorizations."""

    fn: str
    model: CostModel
    x: torch.Tensor  # (B, P) the solutions (Newton-polished where the Hessian is regular)
    x0: torch.Tensor  # (B, P) the starting points
    index: torch.Tensor  # (K,) the problems whose solution gets the IFT gradient
    factor: torch.Tensor  # (K, P, P) Cholesky factors of the matrix each of those solves with
    final_rows: torch.Tensor  # problems whose final cost is finite
    initial_rows: torch.Tensor  # problems whose initial cost is finite


class _DifferentiableSolution(torch.autograd.Function):
    """Identity on ``(x, initial_cost, final_cost)`` in the forward; the IFT in the backward."""

    @staticmethod
    def forward(
        ctx: Any,
        state: _State,
        x: torch.Tensor,
        initial_cost: torch.Tensor,
        final_cost: torch.Tensor,
        x0: torch.Tensor,  # noqa: ARG004 (an input so that it gets its zero gradient)
        *data: torch.Tensor,  # noqa: ARG004 (the inputs the backward differentiates)
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ctx.state = state
        ctx.set_materialize_grads(False)
        return x.clone(), initial_cost.clone(), final_cost.clone()

    @staticmethod
    @once_differentiable
    def backward(
        ctx: Any, x_bar: torch.Tensor | None, initial_bar: torch.Tensor | None, final_bar: torch.Tensor | None
    ) -> tuple[torch.Tensor | None, ...]:
        state: _State = ctx.state
        model = state.model
        needs = ctx.needs_input_grad
        with torch.enable_grad():
            # lambda = H^-1 x_bar on the solved problems; then the gradient in the data of
            # -lambda . g + c_bar F: theta_bar = -d(lambda . g)/dtheta + c_bar dF/dtheta.
            lam = None
            if x_bar is not None and state.index.numel():
                lam = torch.cholesky_solve(x_bar[state.index].unsqueeze(-1), state.factor).squeeze(-1)
            if model.pullback is not None:
                pairs = _closed_form_pairs(state, lam, initial_bar, final_bar)
            else:
                pairs = _autograd_pairs(state, lam, initial_bar, final_bar)
            data_grads = _pull_back(pairs, model.data, needs[5:])
        # The starting point: a converged solution does not move with it (zero, not None, so
        # that a graph whose only leaf is x0 still runs backward).
        x0_grad = torch.zeros_like(state.x0) if needs[4] else None
        return (None, None, None, None, x0_grad, *data_grads)


def _pull_back(
    pairs: list[tuple[torch.Tensor, torch.Tensor]], data: tuple[torch.Tensor, ...], needs: Sequence[bool]
) -> list[torch.Tensor | None]:
    """The data's gradients from ``(tensor, cotangent)`` pairs: a datum's own cotangents are
    added as they are; the others are pulled back through the graph that computed their tensor
    (``weights * mask``, say) by one ``autograd.grad``. A datum nothing reaches gets zeros."""
    grads: list[torch.Tensor | None] = [None] * len(data)
    outputs, cotangents = [], []
    for tensor, cotangent in pairs:
        slot = next((j for j, d in enumerate(data) if d is tensor), None)
        if slot is not None:
            if needs[slot]:
                previous = grads[slot]
                grads[slot] = cotangent if previous is None else previous + cotangent
        elif tensor.requires_grad:
            outputs.append(tensor)
            cotangents.append(cotangent)
    wanted = [j for j, need in enumerate(needs) if need]
    if outputs and wanted:
        # retain_graph: the data's own graph (e.g. weights * mask) is shared with later backward
        # calls through the same solution; what is built here is freed with it.
        pulled = torch.autograd.grad(
            outputs, [data[j] for j in wanted], cotangents, allow_unused=True, retain_graph=True
        )
        for j, grad in zip(wanted, pulled, strict=True):
            if grad is not None:
                previous = grads[j]
                grads[j] = grad if previous is None else previous + grad
    # A datum the cost does not depend on has a zero derivative (exactly).
    return [
        torch.zeros_like(d) if need and grad is None else grad for d, need, grad in zip(data, needs, grads, strict=True)
    ]


def _closed_form_pairs(
    state: _State, lam: torch.Tensor | None, initial_bar: torch.Tensor | None, final_bar: torch.Tensor | None
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The model's closed-form pullback: lambda at the solutions, c_bar at both points."""
    assert state.model.pullback is not None
    pairs: list[tuple[torch.Tensor, torch.Tensor]] = []
    final_lam = None
    if lam is not None:  # lambda lives on state.index, a subset of the finite rows: spread it there
        full = torch.zeros_like(state.x)
        full[state.index] = lam
        final_lam = full[state.final_rows]
    for rows, at, bar, multipliers in (
        (state.final_rows, state.x, final_bar, final_lam),
        (state.initial_rows, state.x0, initial_bar, None),
    ):
        if rows.numel() and (bar is not None or multipliers is not None):
            pairs += state.model.pullback(at[rows].detach(), rows, multipliers, None if bar is None else bar[rows])
    return pairs


def _autograd_pairs(
    state: _State, lam: torch.Tensor | None, initial_bar: torch.Tensor | None, final_bar: torch.Tensor | None
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``-lambda . g + c_bar F`` built by autograd (g by a backward with create_graph: the mixed
    product is then autograd's double backward through the residuals), as one pair."""
    model, terms = state.model, []
    if lam is not None:
        leaf = state.x[state.index].detach().requires_grad_(True)
        cost = model.cost(leaf, state.index)
        if not cost.requires_grad:
            raise _not_differentiable(state.fn)
        (g,) = torch.autograd.grad(cost.sum(), leaf, create_graph=True)
        terms.append(-(lam * g).sum())
    for bar, rows, at in ((final_bar, state.final_rows, state.x), (initial_bar, state.initial_rows, state.x0)):
        if bar is not None and rows.numel():
            terms.append((bar[rows] * model.cost(at[rows].detach(), rows)).sum())
    if not terms:
        return []
    total = sum(terms[1:], start=terms[0])
    return [(total, torch.ones_like(total))]


@dataclass
class Solution:
    """A solve's results with their gradients attached.

    Attributes:
        x: ``(B, P)`` solutions.
        initial_cost, final_cost: ``(B,)``.
        gradient_exact: ``(B,)`` bool, or None when no gradient is attached.
    """

    x: torch.Tensor
    initial_cost: torch.Tensor
    final_cost: torch.Tensor
    gradient_exact: torch.Tensor | None


def wants_gradient(backward: str, tensors: Sequence[torch.Tensor | None]) -> bool:
    """A solve attaches gradients when grad mode is on, ``backward`` is not ``"none"`` and one
    of ``tensors`` requires grad."""
    return (
        backward != "none"
        and torch.is_grad_enabled()
        and any(t is not None and isinstance(t, torch.Tensor) and t.requires_grad for t in tensors)
    )


def differentiable_solution(
    fn: str,
    backward: str,
    model: CostModel,
    gauss_newton: GaussNewton,
    x: torch.Tensor,
    x0: torch.Tensor,
    initial_cost: torch.Tensor,
    final_cost: torch.Tensor,
    status: torch.Tensor,
    options: SolverOptions,
) -> Solution:
    """Attach the ``backward`` (``"implicit"`` or ``"gauss_newton"``) gradient to a solve's results.

    Problems that stopped on a convergence test or at ``max_iterations``, at a finite point,
    get ``-H^-1 dg/dtheta``; ``H`` the full Hessian (``implicit``) or ``J~^T J~``
    (``gauss_newton``). Where that matrix is not positive definite the Marquardt-damped
    Gauss-Newton matrix ``J~^T J~ + clamp(diag(J~^T J~), min_diagonal, max_diagonal)`` takes its
    place (finite, and ``gradient_exact`` false). Every other problem (failed, skipped, too
    few residuals, behind the camera) kept its starting point: its solution gets a zero
    gradient. With ``implicit``, ``x*`` is polished by one Newton step on the full Hessian (the
    solver stops with ``x`` accurate to about ``sqrt(eps)``, which a poorly conditioned ``H``
    would amplify in the gradient), ``H`` evaluated again there, and that point is returned
    (with its cost) where ``H`` is regular at both points and the cost did not rise (beyond
    ``sqrt(eps)`` relative): the solution and its gradient then agree to machine precision.
    ``gradient_exact``: converged,
    ``H`` positive definite at both points and the next Newton step ``|H^-1 g|`` within
    ``sqrt(eps) * (|x| + 1)``, ``eps`` the dtype's (never for ``gauss_newton``).
    """
    B = x.shape[0]
    exact = torch.zeros(B, dtype=torch.bool, device=x.device)
    data = tuple(d for d in model.data if d.requires_grad)
    model = CostModel(
        model.residuals, model.keep, model.loss, model.scale, model.block, data, model.hessian, model.pullback
    )
    converged = torch.isin(status, torch.tensor([int(s) for s in CONVERGED], device=status.device))
    solved = (converged | (status == Status.MAX_ITERATIONS)) & torch.isfinite(x).all(-1) & torch.isfinite(final_cost)
    index = solved.nonzero().squeeze(-1) if data else solved.new_zeros(0, dtype=torch.int64)
    P = x.shape[-1]
    factor = x.new_zeros(0, P, P)
    at = x.detach()  # where the backward evaluates the mixed product and the costs' gradients
    if index.numel():
        xs = x[index].detach()
        with torch.no_grad():
            if backward == "implicit":
                before, g, H = gradient_and_hessian(fn, model, xs, index)
            else:
                g, H = torch.zeros_like(xs), gauss_newton(xs, index)
            factor, info = torch.linalg.cholesky_ex(H)
            regular = (info == 0) & torch.isfinite(factor).flatten(1).all(-1)
            if not bool(regular.all()):
                A = gauss_newton(xs, index) if backward == "implicit" else H
                diagonal = A.diagonal(dim1=-2, dim2=-1).clamp(options.min_diagonal, options.max_diagonal)
                damped, damped_info = torch.linalg.cholesky_ex(A + torch.diag_embed(diagonal))
                factor = torch.where(regular[:, None, None], factor, damped)
                usable = regular | ((damped_info == 0) & torch.isfinite(damped).flatten(1).all(-1))
                index, factor, regular, g, xs = index[usable], factor[usable], regular[usable], g[usable], xs[usable]
                if backward == "implicit":
                    before = before[usable]
            if backward == "implicit" and index.numel():
                newton = torch.cholesky_solve(g.unsqueeze(-1), factor).squeeze(-1)
                tol = torch.finfo(x.dtype).eps ** 0.5
                # The gradient is the exact minimizer's: taken at x* polished by one Newton step
                # (the solver stops with x accurate to about sqrt(eps); the Newton step squares
                # that error, and a poorly conditioned H would amplify it in the gradient).
                # H is taken again there: its error at x* is amplified by H's conditioning too.
                polished = torch.where(regular.unsqueeze(-1), xs - newton, xs)
                # Its cost is compared with the one at x* in the same arithmetic (the solver's may
                # round apart).
                cost_polished, g2, H = gradient_and_hessian(fn, model, polished, index)
                again, again_info = torch.linalg.cholesky_ex(H)
                # The polished point is returned (the point the gradient is exact for: the user's
                # loss is evaluated there too) where H is regular at both points and the cost did
                # not rise (to rounding); elsewhere the solver's x* stays.
                polish = (
                    regular
                    & (again_info == 0)
                    & torch.isfinite(again).flatten(1).all(-1)
                    & torch.isfinite(cost_polished)
                    # "did not rise": beyond rounding, a sum of many terms' (sqrt(eps) relative)
                    & (cost_polished <= before + tol * before.abs())
                )
                factor = torch.where(polish[:, None, None], again, factor)
                at = x.detach().clone()
                at[index] = torch.where(polish.unsqueeze(-1), polished, xs)
                final_cost = final_cost.detach().clone()
                final_cost[index] = torch.where(polish, cost_polished, final_cost[index])
                # Exact: the point the gradient is taken at is stationary to sqrt(eps).
                second = torch.cholesky_solve(g2.unsqueeze(-1), factor).squeeze(-1)
                small = torch.linalg.vector_norm(second, dim=-1) <= tol * (
                    torch.linalg.vector_norm(polished, dim=-1) + 1
                )
                exact[index] = polish & small & converged[index]
    state = _State(
        fn=fn,
        model=model,
        x=at,
        x0=x0.detach(),
        index=index,
        factor=factor,
        final_rows=torch.isfinite(final_cost).nonzero().squeeze(-1),
        initial_rows=torch.isfinite(initial_cost).nonzero().squeeze(-1),
    )
    x_out, initial_out, final_out = _DifferentiableSolution.apply(
        state, at, initial_cost.detach(), final_cost.detach(), x0, *data
    )
    return Solution(x_out, initial_out, final_out, exact)
