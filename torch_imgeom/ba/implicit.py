"""Gradients of a bundle adjustment's solution by the implicit function theorem, through the
Schur complement.

The unknowns ``x`` are the free cameras' tangent parameters and the free points; the data
``theta`` the observations, the fixed cameras, intrinsics and points, and a tensor loss scale.
At the solution ``g(x*, theta) = 0``; the backward solves ``H lambda = x_bar`` with ``H`` the
full Hessian and takes ``theta_bar = -d(lambda . g)/dtheta`` (docs/differentiable_solvers.md).

``H`` has the sparsity of ``J^T J``: each observation couples one camera and one point, so its
per-observation Hessian block ``(tangent + 3)^2`` (``torch.func.hessian`` of the observation's
cost, vmapped) is all there is. The points are eliminated as in the forward's Schur solver:
``S = H_cc - sum_p H_cp H_pp^-1 H_pc`` over the pairs of observations of each point, solved
densely; ``lambda_p = H_pp^-1 (x_bar_p - H_pc lambda_c)``. A singular ``S`` (the gauge: 7
degrees of freedom without fixed cameras, scale with one) is solved by its pseudo-inverse;
the gradient is then exact for losses invariant under that gauge (reprojections, relative
poses, ratios of distances), and ``gauge_dimension`` says how many directions were left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch.autograd.function import once_differentiable

from .._linalg import squared_norm
from ..lm import Loss
from .cameras import CameraModel
from .problem import Structure


@dataclass
class Variables:
    """Which entries of ``cameras`` and ``points`` are the unknowns (free, observed)."""

    cameras: torch.Tensor  # (Cf,) int64 rows of the free observed cameras
    points: torch.Tensor  # (Nf,) rows of the free observed points
    tangent: int  # leading camera parameters that are free
    camera_slot: torch.Tensor  # (C,) row in x_c, -1 if not a variable
    point_slot: torch.Tensor  # (N,)

    @classmethod
    def of_structure(cls, s: Structure) -> Variables:
        """The free cameras and points that some observation sees: a whole problem's
        ``Structure`` numbers them so already (``camera_slot``, ``point_slot``)."""
        return cls(s.free_cameras, s.free_points, s.tangent, s.camera_slot, s.point_slot)

    def assemble(
        self, xc: torch.Tensor, xp: torch.Tensor, cameras: torch.Tensor, points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Cameras and points with the unknowns put in (differentiable in all four)."""
        head = cameras[:, : self.tangent].index_put((self.cameras,), xc)
        return torch.cat([head, cameras[:, self.tangent :]], dim=-1), points.index_put((self.points,), xp)

    def extract(self, cameras: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return cameras[self.cameras, : self.tangent], points[self.points]


@dataclass
class Problem:
    model: CameraModel
    variables: Variables
    camera_index: torch.Tensor
    point_index: torch.Tensor
    loss: Loss
    scale: torch.Tensor | None
    # theta: (cameras, points, observations)
    cameras: torch.Tensor
    points: torch.Tensor
    observations: torch.Tensor

    def cost(self, xc: torch.Tensor, xp: torch.Tensor) -> torch.Tensor:
        cameras, points = self.variables.assemble(xc, xp, self.cameras, self.points)
        r = self.model.project(cameras[self.camera_index], points[self.point_index]) - self.observations
        s = squared_norm(r)
        rho = s if self.loss.trivial else self.loss.rho(s, self.scale)[0]
        return 0.5 * rho.sum()

    def blocks(self, xc: torch.Tensor, xp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-observation Hessian blocks of the cost: ``(H_cc (O, t, t), H_cp (O, t, 3), H_pp (O, 3, 3))``."""
        with torch.no_grad():
            cameras, points = self.variables.assemble(xc, xp, self.cameras.detach(), self.points.detach())
            cam, pt = cameras[self.camera_index], points[self.point_index]
        t = self.variables.tangent
        loss, scale = self.loss, None if self.scale is None else self.scale.detach()
        model = self.model

        def one(head: torch.Tensor, rest: torch.Tensor, point: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
            r = model.project(torch.cat([head, rest])[None], point[None])[0] - observed
            s = (r * r).sum()
            return 0.5 * (s if loss.trivial else loss.rho(s, scale)[0])

        hessian = torch.func.vmap(torch.func.hessian(one, argnums=(0, 2)))
        (hcc, hcp), (_, hpp) = hessian(cam[:, :t], cam[:, t:], pt, self.observations.detach())
        return hcc, hcp, hpp


def _pinv_psd(A: torch.Tensor, rtol: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pseudo-inverse of symmetric ``A (*, n, n)``; the count of its null and of its negative
    eigenvalues (beyond ``rtol`` times the largest magnitude)."""
    values, vectors = torch.linalg.eigh(A)
    cutoff = rtol * values.abs().amax(-1, keepdim=True).clamp(min=torch.finfo(A.dtype).tiny)
    null = values.abs() <= cutoff
    inverse = torch.where(null, 0.0, 1.0 / torch.where(null, 1.0, values))
    return (vectors * inverse.unsqueeze(-2)) @ vectors.transpose(-1, -2), null.sum(-1), (values < -cutoff).sum(-1)


@dataclass
class SchurSolver:
    """``H lambda = v`` by eliminating the points, from the per-observation blocks."""

    S_inverse: torch.Tensor  # (Cf t, Cf t)
    W: torch.Tensor  # (Nf, 3, 3) H_pp^+ per point
    E: torch.Tensor  # (K, t, 3) H_cp of the observations that couple two variables
    obs_camera: torch.Tensor  # (K,) camera slot
    obs_point: torch.Tensor  # (K,) point slot
    null_cameras: int  # null directions of S
    null_points: int  # points whose H_pp is singular
    indefinite: bool  # a negative eigenvalue: not a minimum

    @classmethod
    def build(cls, problem: Problem, xc: torch.Tensor, xp: torch.Tensor) -> SchurSolver:
        v = problem.variables
        hcc, hcp, hpp = problem.blocks(xc, xp)
        cs, ps = v.camera_slot[problem.camera_index], v.point_slot[problem.point_index]
        Cf, Nf, t = xc.shape[0], xp.shape[0], v.tangent
        rtol = torch.finfo(xc.dtype).eps ** 0.5 * 1e-2
        Hcc = hcc.new_zeros(Cf, t, t).index_add_(0, cs[cs >= 0], hcc[cs >= 0])
        Hpp = hpp.new_zeros(Nf, 3, 3).index_add_(0, ps[ps >= 0], hpp[ps >= 0])
        W, null_p, negative_p = _pinv_psd(Hpp, rtol)
        both = ((cs >= 0) & (ps >= 0)).nonzero().squeeze(-1)
        both = both[torch.argsort(ps[both], stable=True)]
        E, oc, op = hcp[both], cs[both], ps[both]
        # Every pair of observations of one point: S -= E_1 W_p E_2^T at (camera 1, camera 2).
        counts = torch.bincount(op, minlength=Nf)
        starts = torch.cumsum(counts, 0) - counts
        per = counts[op]
        first = torch.repeat_interleave(torch.arange(op.numel(), device=op.device), per)
        within = torch.arange(first.numel(), device=op.device) - torch.repeat_interleave(
            torch.cumsum(per, 0) - per, per
        )
        second = starts[op[first]] + within
        S4 = hcc.new_zeros(Cf, Cf, t, t)
        S4[torch.arange(Cf), torch.arange(Cf)] = Hcc
        pair = E[first] @ W[op[first]] @ E[second].transpose(-1, -2)
        S4.index_put_((oc[first], oc[second]), -pair, accumulate=True)
        S = S4.permute(0, 2, 1, 3).reshape(Cf * t, Cf * t)
        S_inverse, null_c, negative_c = _pinv_psd(S, rtol)
        return cls(
            S_inverse, W, E, oc, op, int(null_c), int(null_p.sum()), bool(negative_c > 0) or bool(negative_p.any())
        )

    def solve(self, vc: torch.Tensor, vp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        Cf, t = vc.shape
        Wv = (self.W @ vp.unsqueeze(-1)).squeeze(-1)  # (Nf, 3)
        rhs = vc.clone().index_add_(0, self.obs_camera, -(self.E @ Wv[self.obs_point].unsqueeze(-1)).squeeze(-1))
        lc = (self.S_inverse @ rhs.reshape(-1)).reshape(Cf, t)
        coupled = (self.E.transpose(-1, -2) @ lc[self.obs_camera].unsqueeze(-1)).squeeze(-1)
        rest = vp.clone().index_add_(0, self.obs_point, -coupled)
        return lc, (self.W @ rest.unsqueeze(-1)).squeeze(-1)


def gradient(problem: Problem, xc: torch.Tensor, xp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.enable_grad():
        a, b = xc.detach().requires_grad_(True), xp.detach().requires_grad_(True)
        ga, gb = torch.autograd.grad(problem.cost(a, b), (a, b), allow_unused=True)
    return (torch.zeros_like(xc) if ga is None else ga), (torch.zeros_like(xp) if gb is None else gb)


@dataclass
class _State:
    problem: Problem
    solver: SchurSolver
    xc: torch.Tensor
    xp: torch.Tensor


class _AdjustedVariables(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        state: _State,
        xc: torch.Tensor,
        xp: torch.Tensor,
        *data: torch.Tensor,  # noqa: ARG004 (the inputs the backward differentiates)
    ) -> tuple[torch.Tensor, torch.Tensor]:
        ctx.state = state
        return xc.clone(), xp.clone()

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, xc_bar: torch.Tensor, xp_bar: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        state: _State = ctx.state
        problem = state.problem
        lc, lp = state.solver.solve(xc_bar, xp_bar)
        data = (problem.cameras, problem.points, problem.observations, problem.scale)
        wanted = [d for d, need in zip(data, ctx.needs_input_grad[3:], strict=True) if need and d is not None]
        with torch.enable_grad():
            a, b = state.xc.detach().requires_grad_(True), state.xp.detach().requires_grad_(True)
            ga, gb = torch.autograd.grad(problem.cost(a, b), (a, b), create_graph=True, allow_unused=True)
            total = sum(((lam * g).sum() for lam, g in ((lc, ga), (lp, gb)) if g is not None), start=a.new_zeros(()))
            grads = list(torch.autograd.grad(-total, wanted, allow_unused=True, retain_graph=True)) if wanted else []
        out: list[torch.Tensor | None] = []
        for d, need in zip(data, ctx.needs_input_grad[3:], strict=True):
            if need and d is not None:
                grad = grads.pop(0)
                out.append(torch.zeros_like(d) if grad is None else grad)
            else:
                out.append(None)
        return (None, None, None, *out)


@dataclass
class AdjustedSolution:
    cameras: torch.Tensor
    points: torch.Tensor
    gradient_exact: bool
    gauge_dimension: int
    final_cost: float  # at the returned (polished) point


def differentiable_adjustment(
    model: CameraModel,
    backward: str,
    variables: Variables,
    camera_index: torch.Tensor,
    point_index: torch.Tensor,
    loss: Loss,
    scale: torch.Tensor | None,
    cameras_in: torch.Tensor,
    points_in: torch.Tensor,
    observations: torch.Tensor,
    cameras_out: torch.Tensor,
    points_out: torch.Tensor,
    converged: bool,
) -> AdjustedSolution:
    """The solution with its ``backward`` (implicit or gauss_newton) gradient attached."""
    problem = Problem(model, variables, camera_index, point_index, loss, scale, cameras_in, points_in, observations)
    xc, xp = variables.extract(cameras_out.detach(), points_out.detach())
    if backward == "gauss_newton":
        problem_gn = _GaussNewtonProblem(problem)
        solver = SchurSolver.build(problem_gn, xc, xp)
    else:
        solver = SchurSolver.build(problem, xc, xp)
        # One Newton step (pseudo-inverse: along no gauge direction) polishes x*, as in the batched solver.
        gc, gp = gradient(problem, xc, xp)
        dc, dp = solver.solve(gc, gp)
        with torch.no_grad():
            before, after = problem.cost(xc, xp), problem.cost(xc - dc, xp - dp)
        # Returned, like the batched solvers' polished point, unless the cost rose beyond rounding.
        tol = torch.finfo(xc.dtype).eps ** 0.5
        if bool(torch.isfinite(after)) and float(after) <= float(before) + tol * abs(float(before)):
            xc, xp = xc - dc, xp - dp
            solver = SchurSolver.build(problem, xc, xp)
    state = _State(problem, solver, xc, xp)
    data = (cameras_in, points_in, observations, scale)
    xc_out, xp_out = _AdjustedVariables.apply(state, xc, xp, *data)
    cameras, points = variables.assemble(xc_out, xp_out, cameras_in, points_in)
    exact = backward == "implicit" and converged and solver.null_points == 0 and not solver.indefinite
    with torch.no_grad():
        cost = float(problem.cost(xc, xp))
    return AdjustedSolution(cameras, points, exact, solver.null_cameras + 3 * solver.null_points, cost)


class _GaussNewtonProblem(Problem):
    """The same problem whose observation blocks are ``J~^T J~`` (no curvature terms)."""

    def __init__(self, problem: Problem) -> None:
        super().__init__(**vars(problem))

    def blocks(self, xc: torch.Tensor, xp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            cameras, points = self.variables.assemble(xc, xp, self.cameras.detach(), self.points.detach())
            predicted, Jc, Jp = self.model.project_jacobians(cameras[self.camera_index], points[self.point_index])
            Jc = Jc[..., : self.variables.tangent]
            if not self.loss.trivial:
                r = predicted - self.observations.detach()
                drho = self.loss.rho(squared_norm(r), None if self.scale is None else self.scale.detach())[1]
                root = drho.sqrt()[:, None, None]
                Jc, Jp = Jc * root, Jp * root
            return Jc.transpose(-1, -2) @ Jc, Jc.transpose(-1, -2) @ Jp, Jp.transpose(-1, -2) @ Jp


@dataclass
class CovarianceProblem:
    """What ``BundleAdjustmentResult.covariance`` evaluates: the problem, without gradients."""

    model: CameraModel
    variables: Variables
    camera_index: torch.Tensor
    point_index: torch.Tensor
    loss: Loss
    cameras: torch.Tensor
    points: torch.Tensor
    observations: torch.Tensor

    def blocks(
        self,
        cameras: torch.Tensor,
        points: torch.Tensor,
        chosen_cameras: Any = None,
        chosen_points: Any = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        v = self.variables
        problem = _GaussNewtonProblem(
            Problem(
                self.model,
                v,
                self.camera_index,
                self.point_index,
                self.loss,
                None,
                self.cameras,
                self.points,
                self.observations,
            )
        )
        xc, xp = v.extract(cameras, points)

        def slots(chosen: Any, slot: torch.Tensor, default: torch.Tensor, what: str) -> torch.Tensor:
            rows = default if chosen is None else torch.as_tensor(chosen, dtype=torch.int64).reshape(-1)
            if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= slot.numel()):
                raise ValueError(
                    f"covariance: {what} indices must be in 0..{slot.numel() - 1}, got {rows.tolist()[:10]}"
                )
            picked = slot[rows]
            if bool((picked < 0).any()):
                bad = rows[picked < 0].tolist()[:10]
                raise ValueError(f"covariance: {what} {bad} are fixed or unobserved: they have no covariance")
            return picked

        cs = slots(chosen_cameras, v.camera_slot, v.cameras, "camera")
        ps = slots(chosen_points, v.point_slot, v.points[:0], "point")
        with torch.no_grad():
            solver = SchurSolver.build(problem, xc, xp)
        if solver.null_cameras or solver.null_points:
            raise ValueError(
                f"covariance: J~^T J~ is singular ({solver.null_cameras} camera directions, {solver.null_points} "
                "points): the gauge is not fixed (fix two cameras, or one and the scale) or a point is seen once"
            )
        t = v.tangent
        Sinv = solver.S_inverse.reshape(xc.shape[0], t, xc.shape[0], t)
        camera_cov = Sinv[cs, :, cs, :] if cs.numel() else xc.new_zeros(0, t, t)
        # A point's block: W + W Z S^-1 Z^T W, Z its H_pc stacked over the cameras that see it.
        Cf = xc.shape[0]
        point_cov = xp.new_zeros(ps.numel(), 3, 3)
        for k, p in enumerate(ps.tolist()):
            rows = (solver.obs_point == p).nonzero().squeeze(-1)
            Z = xc.new_zeros(3, Cf, t).index_add_(1, solver.obs_camera[rows], solver.E[rows].permute(2, 0, 1))
            Z = Z.reshape(3, Cf * t)
            W = solver.W[p]
            point_cov[k] = W + W @ Z @ solver.S_inverse @ Z.T @ W
        return camera_cov, point_cov
