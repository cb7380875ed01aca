"""Ceres's ``TrustRegionMinimizer`` for one coupled problem, step by named step.

The loop is Ceres's (``trust_region_minimizer.cc``): iteration zero (evaluate, Jacobi scaling,
gradient test), then until a test stops it: compute the trust-region step (the LM strategy's
damping, the Schur solver), reject it as invalid if its model decrease is not positive,
evaluate the candidate, stop on the parameter or the function tolerance, and accept (move,
re-linearize, grow the radius) or reject (shrink the radius). Gradient, iteration and radius
tests close each iteration. The strategy (radius, decrease factor), the options and the
statuses are those of ``torch_imgeom.lm``, shared with the batched solver of ``refine``.

Every sum over observations or points goes through ``comm``, so that the same loop runs on
one process or on points partitioned over ``torch.distributed`` ranks.

On one process with ``dense_schur`` or ``iterative_schur``, block unknowns, no callback and a camera model with C++
kernels, the whole loop runs in C++ (``csrc/ba_minimizer.cpp``: the same steps, tests and
statuses); this loop is its tested twin. ``cpp_loop_runs`` decides; ``run_loop_in_cpp = False``
keeps every solve here.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from .._linalg import squared_norm
from ..lm import LevenbergMarquardtStrategy, Loss, SolverOptions, Status
from ..lm.losses import LOSS_CODES
from ..lm.options import CPP_OPTIONS
from . import linear
from .cameras import CameraModel
from .comm import Communicator
from .problem import Structure
from .unknowns import BlockUnknowns, SharedUnknowns

#: Whether a solve the C++ loop can take runs there (``cpp_loop_runs``); False: always this loop.
run_loop_in_cpp = True


class Reason(enum.IntEnum):
    """Why the loop stopped, in more detail than its ``Status`` (the codes of csrc/ba_minimizer.cpp)."""

    START_NOT_FINITE = 1
    PARAMETER_STEP = 2
    FUNCTION_CHANGE = 3
    ACCEPTED_NOT_FINITE = 4
    INVALID_STEPS = 5
    ITERATIONS = 6
    GRADIENT = 7
    SHRANK_ON_NON_FINITE = 8
    RADIUS = 9


_MESSAGES = {
    Reason.START_NOT_FINITE: "residuals or Jacobians are not finite at the start",
    Reason.PARAMETER_STEP: "Parameter tolerance reached: |step| {:.3e}",
    Reason.FUNCTION_CHANGE: "Function tolerance reached: |cost_change|/cost {:.3e}",
    Reason.ACCEPTED_NOT_FINITE: "the Jacobian is not finite at the accepted point",
    Reason.INVALID_STEPS: "{:.0f} invalid steps in a row (linear solver failures)",
    Reason.ITERATIONS: "Maximum number of iterations reached: {:.0f}",
    Reason.GRADIENT: "Gradient tolerance reached: {:.3e}",
    Reason.SHRANK_ON_NON_FINITE: "the trust region shrank to nothing on non-finite candidates",
    Reason.RADIUS: "Minimum trust region radius reached: {:.3e}",
}


def _stopped(status: Status, reason: Reason, value: float = 0.0) -> tuple[Status, str]:
    """``(status, message)`` of a stop; the one table of messages for both loops."""
    return status, _MESSAGES[reason].format(value)


#: The options ``ba_minimize`` takes, in its order (csrc/ba_minimizer.cpp's ``Options``).
_CPP_OPTIONS = (
    *CPP_OPTIONS,
    "jacobi_scaling",
    "max_consecutive_invalid_steps",
    "max_linear_solver_iterations",
    "eta",
    "residual_reset_period",
)


def _cpp_projection(model: CameraModel) -> str | None:
    """The qualified name of the model's C++ projection op, if it has one (``CameraModel``)."""
    return getattr(model, "cpp_projection", None)


@dataclass
class IterationSummary:
    """One row of the solver's trace, with Ceres's ``IterationSummary`` fields."""

    iteration: int
    cost: float
    cost_change: float
    gradient_max_norm: float
    step_norm: float
    relative_decrease: float
    trust_region_radius: float
    linear_solver_iterations: int
    step_is_successful: bool
    time: float  # seconds since the solve started


@dataclass
class MinimizerOutcome:
    cameras: torch.Tensor
    points: torch.Tensor
    initial_cost: float
    final_cost: float
    status: Status
    message: str
    history: list[IterationSummary] = field(default_factory=list)


@dataclass
class _Linearization:
    cost: float  # of the active observations, summed over ranks
    r: torch.Tensor  # (O, 2), corrected by the loss
    Jc: torch.Tensor  # (O, 2, nc)
    Jp: torch.Tensor  # (O, 2, 3)


class Evaluator:
    """Residuals, cost and Jacobians of this process's observations; Plus of the parameters."""

    def __init__(
        self,
        model: CameraModel,
        structure: Structure,
        camera_index: torch.Tensor,
        point_index: torch.Tensor,
        observations: torch.Tensor,
        loss: Loss,
        comm: Communicator,
        unknowns: SharedUnknowns | None = None,
    ) -> None:
        self.model, self.s, self.loss, self.comm = model, structure, loss, comm
        self.camera_index, self.point_index, self.observations = camera_index, point_index, observations
        self.tangent = structure.tangent
        self.free_cameras, self.free_points = structure.free_cameras, structure.free_points
        # the camera-side unknowns: each free camera's own block, or columns shared between cameras
        self.unknowns: BlockUnknowns | SharedUnknowns = (
            unknowns if unknowns is not None else BlockUnknowns(self.free_cameras.numel(), self.tangent)
        )

    def _observed(self, cameras: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The camera and the point of each observation. index_select: the same rows as
        ``cameras[index]``, 2.6-3.4x faster (Ladybug's 31,843 observations: 0.22 against 0.76 ms
        for the cameras, 1 thread)."""
        return cameras.index_select(0, self.camera_index), points.index_select(0, self.point_index)

    def _residuals(self, cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return self.model.project(*self._observed(cameras, points)) - self.observations

    def _cost(self, r: torch.Tensor) -> torch.Tensor:
        s = squared_norm(r)
        if self.loss.trivial:
            return 0.5 * s
        return 0.5 * self.loss.rho(s)[0]

    def cost(self, cameras: torch.Tensor, points: torch.Tensor) -> tuple[float, float]:
        """(cost of the active observations, total cost), summed over ranks; inf if not finite."""
        per_obs = self._cost(self._residuals(cameras, points))
        both = self.comm.sum(torch.stack([per_obs[self.s.active].sum(), per_obs.sum()]))
        active, total = float(both[0]), float(both[1])
        return (active if math.isfinite(active) else math.inf), (total if math.isfinite(total) else math.inf)

    def linearize(self, cameras: torch.Tensor, points: torch.Tensor) -> _Linearization:
        """Corrected residuals and Jacobians (Ceres's loss corrector) and the cost."""
        predicted, Jc, Jp = self.model.project_jacobians(*self._observed(cameras, points))
        # fixed intrinsics: the tangent space is the first columns (shared unknowns: chosen columns)
        columns = self.unknowns.columns
        Jc = Jc[..., : self.tangent] if columns is None else Jc.index_select(-1, columns)
        r = predicted - self.observations
        s = squared_norm(r)
        if self.loss.trivial:
            cost = 0.5 * s
        else:
            rho, drho = self.loss.rho(s)
            cost = 0.5 * rho
            root = torch.sqrt(drho)
            r, Jc, Jp = r * root.unsqueeze(-1), Jc * root[:, None, None], Jp * root[:, None, None]
        total = float(self.comm.sum(cost[self.s.active].sum().reshape(1)))
        return _Linearization(total if math.isfinite(total) else math.inf, r, Jc.contiguous(), Jp.contiguous())

    def scaled(
        self, here: _Linearization, camera_scale: torch.Tensor, point_scale: torch.Tensor
    ) -> linear.Scaled | None:
        """The scaled linearization, its column norms and gradient summed over ranks; None if not finite.

        ``camera_scale`` and the returned camera norms and gradient are per unknown (``unknowns``).
        """
        per_camera_scale = self.unknowns.to_cameras(camera_scale)
        out = linear.scale(here.Jc, here.Jp, here.r, self.s, per_camera_scale, point_scale)
        finite = self.comm.min(
            torch.tensor([1.0 if out.finite and math.isfinite(here.cost) else 0.0], dtype=torch.float64)
        )
        if float(finite) <= 0:
            return None
        out.camera_norms = self.unknowns.to_unknowns(self.comm.sum(out.camera_norms))
        out.camera_gradient = self.unknowns.to_unknowns(self.comm.sum(out.camera_gradient))
        return out

    def plus(
        self, cameras: torch.Tensor, points: torch.Tensor, delta_cameras: torch.Tensor, delta_points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """x + delta on the free parameters (fixed intrinsics and fixed blocks untouched);
        ``delta_cameras`` per unknown."""
        new_cameras = cameras.clone()
        step = self.unknowns.to_cameras(delta_cameras)
        if self.unknowns.columns is None:
            new_cameras[self.free_cameras, : self.tangent] += step
        else:
            new_cameras[self.free_cameras[:, None], self.unknowns.columns] += step
        new_points = points.clone()
        new_points[self.free_points] += delta_points
        return new_cameras, new_points

    def norm(self, cameras: torch.Tensor, points: torch.Tensor) -> float:
        """|x| over the free parameter blocks (ambient: fixed intrinsics included), as Ceres."""
        cam = self.unknowns.ambient_norm2(cameras, self.free_cameras)  # replicated on every rank
        pts = self.comm.sum((points[self.free_points] ** 2).sum().reshape(1))
        return math.sqrt(float(cam) + float(pts))


class TrustRegionMinimizer:
    """One coupled problem, Ceres's loop (see the module docstring)."""

    def __init__(
        self,
        evaluator: Evaluator,
        options: SolverOptions,
        solver: str,
        callback: Callable[[IterationSummary], None] | None,
        kernel: bool,
    ) -> None:
        """``kernel``: the solve's ``use_cpp`` (``bundle_adjust`` decides it once)."""
        self.e, self.options, self.solver, self.callback = evaluator, options, solver, callback
        self.kernel = kernel
        self.linear_solver = linear.LINEAR_SOLVERS[solver](options, evaluator.tangent)
        self.history: list[IterationSummary] = []

    # --- the loop --------------------------------------------------------------------------

    def cpp_loop_runs(self, cameras: torch.Tensor) -> bool:
        """Whether this solve runs in C++ (``csrc/ba_minimizer.cpp``): one process, dense or iterative Schur,
        block unknowns, no callback (it would see every iteration as it happens), and a camera
        model whose projection has C++ kernels that run for these tensors."""
        e = self.e
        projection = _cpp_projection(e.model)
        return (
            run_loop_in_cpp
            and projection is not None
            and self.solver in ("dense_schur", "iterative_schur")
            and self.callback is None
            and e.comm.world_size == 1
            and not e.unknowns.shared
            and cameras.dtype in (torch.float32, torch.float64)
            # the solve's use_cpp: the same rule as runs_on_cpp of the projection for these tensors
            and self.kernel
        )

    def minimize_in_cpp(self, cameras: torch.Tensor, points: torch.Tensor) -> MinimizerOutcome:
        """The whole loop in one call of the C++ op ``ba_minimize``, projecting by the model's
        ``cpp_projection`` op."""
        e, o = self.e, self.options
        s = e.s
        solved_cameras, solved_points, history, summary = torch.ops.torch_imgeom.ba_minimize(
            cameras, points, e.camera_index, e.point_index, e.observations, s.obs_camera, s.point_order,
            s.point_offsets, s.active, e.free_cameras, e.free_points, e.tangent, _cpp_projection(e.model), self.solver,
            LOSS_CODES[e.loss.name], float(e.loss.scale), [float(getattr(o, name)) for name in _CPP_OPTIONS],
        )  # fmt: skip
        # the op's columns are IterationSummary's fields, in order (positional: 20 us for 8 rows, keywords 32)
        self.history.extend(
            IterationSummary(int(i), cost, change, gradient, step, decrease, radius, int(linear), bool(ok), t)
            for i, cost, change, gradient, step, decrease, radius, linear, ok, t in history.tolist()
        )
        initial, final, status, reason, value = summary.tolist()
        status, message = _stopped(Status(int(status)), Reason(int(reason)), value)
        return MinimizerOutcome(solved_cameras, solved_points, initial, final, status, message, self.history)

    def minimize(self, cameras: torch.Tensor, points: torch.Tensor) -> MinimizerOutcome:
        if self.cpp_loop_runs(cameras):
            return self.minimize_in_cpp(cameras, points)
        self.start = time.perf_counter()
        self.cameras, self.points = cameras.clone(), points.clone()
        dtype, device = cameras.dtype, cameras.device
        self.strategy = LevenbergMarquardtStrategy((), self.options, dtype, device)
        self.invalid_in_a_row = 0
        status = self.iteration_zero()
        self.initial_cost = self.total_cost
        while status is None:
            status = self.iterate()
        return MinimizerOutcome(
            self.cameras, self.points, self.initial_cost, self.total_cost, status[0], status[1], self.history
        )

    def iteration_zero(self) -> tuple[Status, str] | None:
        here = self.e.linearize(self.cameras, self.points)
        self.cost, self.total_cost = self.e.cost(self.cameras, self.points)
        ones_c = here.Jc.new_ones(self.e.unknowns.size)
        ones_p = here.Jp.new_ones(self.e.free_points.numel(), 3)
        unscaled = self.e.scaled(here, ones_c, ones_p)
        if unscaled is None:
            return _stopped(Status.NUMERICAL_FAILURE, Reason.START_NOT_FINITE)
        if self.options.jacobi_scaling:  # once, at the start: 1 / (1 + |column|), as Ceres
            self.camera_scale = 1.0 / (1.0 + torch.sqrt(unscaled.camera_norms))
            self.point_scale = 1.0 / (1.0 + torch.sqrt(unscaled.point_norms))
            del unscaled  # a copy of the Jacobian: not alive beside the scaled one (peak memory)
            scaled = self.e.scaled(here, self.camera_scale, self.point_scale)
            assert scaled is not None
        else:
            self.camera_scale, self.point_scale, scaled = ones_c, ones_p, unscaled
        # the residuals, not the linearization: its unscaled Jacobian is not read again
        self.residuals, self.scaled = here.r, scaled
        self.x_norm = self.e.norm(self.cameras, self.points)
        self.gradient_max_norm = self.gradient_norm(scaled)
        self.record(0, 0.0, 0.0, 0.0, 0, True)
        return self.finalize_iteration(step_is_successful=True)

    def iterate(self) -> tuple[Status, str] | None:
        iteration = self.history[-1].iteration + 1
        step = self.compute_trust_region_step()
        if step is None:
            return self.handle_invalid_step(iteration)
        delta_cameras, delta_points, model_cost_change, linear_iterations = step
        candidate = self.e.plus(self.cameras, self.points, delta_cameras, delta_points)
        candidate_cost, candidate_total = self.e.cost(*candidate)
        step_norm = math.sqrt(
            float((delta_cameras**2).sum()) + float(self.e.comm.sum((delta_points**2).sum().reshape(1)))
        )
        o = self.options
        # A tiny step onto a non-finite cost is no convergence (as in refine): the radius
        # shrinks on, to NUMERICAL_FAILURE at its minimum if no finite candidate turns up.
        if math.isfinite(candidate_cost) and step_norm <= o.parameter_tolerance * (self.x_norm + o.parameter_tolerance):
            return _stopped(Status.PARAMETER_TOLERANCE, Reason.PARAMETER_STEP, step_norm)
        cost_change = self.cost - candidate_cost
        if abs(cost_change) <= o.function_tolerance * self.cost:
            return _stopped(Status.FUNCTION_TOLERANCE, Reason.FUNCTION_CHANGE, abs(cost_change) / self.cost)
        relative_decrease = cost_change / model_cost_change
        if relative_decrease > o.min_relative_decrease:
            failure = self.handle_successful_step(candidate, candidate_cost, candidate_total)
            if failure is not None:
                return failure
            self.strategy.step_accepted(relative_decrease)
            successful = True
        else:
            self.strategy.step_rejected()
            successful = False
            self.candidate_finite = math.isfinite(candidate_cost)
        self.record(
            iteration,
            cost_change,
            step_norm,
            relative_decrease,
            linear_iterations,
            successful,
            cost=None if successful else candidate_total,
        )
        return self.finalize_iteration(step_is_successful=successful)

    # --- the named steps ---------------------------------------------------------------------

    def compute_trust_region_step(self) -> tuple[torch.Tensor, torch.Tensor, float, int] | None:
        """The LM step on the scaled Jacobian, unscaled; None where it is invalid."""
        sc = self.scaled
        Jc, Jp, r = sc.Jc, sc.Jp, self.residuals
        s = self.e.s
        comm = self.e.comm
        unknowns = self.e.unknowns
        camera_damping = self.strategy.damping(sc.camera_norms)  # per unknown
        if comm.rank > 0:  # the camera blocks are summed over ranks: D^2 once, from rank 0
            camera_damping = torch.zeros_like(camera_damping)
        point_damping = self.strategy.damping(sc.point_norms)
        normals = linear.eliminate(
            Jc, Jp, r, s, unknowns.kernel_damping(camera_damping), point_damping, self.linear_solver.dense
        )
        # Camera quantities are sums over every rank's observations. ftf stays this rank's own
        # part: the PCG mat-vec adds it to this rank's point terms, then sums over ranks.
        normals.rhs = comm.sum(normals.rhs)
        normals.camera_blocks = comm.sum(normals.camera_blocks)
        if normals.S is not None:
            normals.S = comm.sum(normals.S)
        blocks = normals

        def block_matvec(v: torch.Tensor) -> torch.Tensor:
            return comm.sum(linear.schur_matvec(Jc, Jp, s, blocks, v))

        # the system of the unknowns (shared columns: M^T S M + D^2), its mat-vec and preconditioner
        normals, preconditioner = unknowns.reduce(blocks, camera_damping, not self.linear_solver.dense)
        matvec = unknowns.matvec(block_matvec, camera_damping)
        y_unknowns, iterations = self.linear_solver.solve(normals, matvec, preconditioner)
        if y_unknowns is None or not bool(torch.isfinite(y_unknowns).all()):
            return None
        y_cameras = unknowns.to_cameras(y_unknowns).reshape(-1)
        y_points, model_part = linear.back_substitute(Jc, Jp, r, s, blocks, y_cameras)
        # solved J y = r, the step is -y; its model cost change -(J step)'(r + J step / 2)
        model_cost_change = float(comm.sum(torch.tensor([model_part], dtype=torch.float64)))
        if not model_cost_change > 0.0:  # also false for nan: an invalid step
            return None
        return -y_unknowns * self.camera_scale, -y_points * self.point_scale, model_cost_change, iterations

    def handle_invalid_step(self, iteration: int) -> tuple[Status, str] | None:
        self.invalid_in_a_row += 1
        if self.invalid_in_a_row >= self.options.max_consecutive_invalid_steps:
            return _stopped(Status.NUMERICAL_FAILURE, Reason.INVALID_STEPS, self.invalid_in_a_row)
        self.strategy.step_rejected()
        self.candidate_finite = True
        self.record(iteration, 0.0, 0.0, 0.0, 0, False, gradient_max_norm=self.history[-1].gradient_max_norm)
        return self.finalize_iteration(step_is_successful=False)

    def handle_successful_step(
        self, candidate: tuple[torch.Tensor, torch.Tensor], candidate_cost: float, candidate_total: float
    ) -> tuple[Status, str] | None:
        cameras, points = candidate
        # The old Jacobians go before the new ones are made (peak memory): the solve stops on a
        # non-finite one, and nothing reads the old ones after an accepted step either way.
        del self.residuals, self.scaled
        here = self.e.linearize(cameras, points)
        scaled = self.e.scaled(here, self.camera_scale, self.point_scale)
        if scaled is None:  # Ceres: "Residual and Jacobian evaluation failed" at an accepted point
            return _stopped(Status.NUMERICAL_FAILURE, Reason.ACCEPTED_NOT_FINITE)
        self.invalid_in_a_row = 0
        self.cameras, self.points, self.residuals, self.scaled = cameras, points, here.r, scaled
        self.cost, self.total_cost = candidate_cost, candidate_total
        self.x_norm = self.e.norm(cameras, points)
        self.gradient_max_norm = self.gradient_norm(scaled)
        return None

    def finalize_iteration(self, step_is_successful: bool) -> tuple[Status, str] | None:
        o = self.options
        last = self.history[-1]
        if last.iteration >= o.max_iterations:
            return _stopped(Status.MAX_ITERATIONS, Reason.ITERATIONS, last.iteration)
        if step_is_successful and last.gradient_max_norm <= o.gradient_tolerance:
            return _stopped(Status.GRADIENT_TOLERANCE, Reason.GRADIENT, last.gradient_max_norm)
        if last.trust_region_radius <= o.min_trust_region_radius:
            if not step_is_successful and not getattr(self, "candidate_finite", True):
                return _stopped(Status.NUMERICAL_FAILURE, Reason.SHRANK_ON_NON_FINITE)
            return _stopped(Status.MIN_TRUST_REGION_RADIUS, Reason.RADIUS, last.trust_region_radius)
        return None

    # --- helpers -------------------------------------------------------------------------------

    def gradient_norm(self, scaled: linear.Scaled) -> float:
        """max |J^T r| over the free parameters (the unscaled gradient), as Ceres's test."""
        g_cam, g_pt = scaled.camera_gradient, scaled.point_gradient
        local = max(
            float(g_cam.abs().max()) if g_cam.numel() else 0.0, float(g_pt.abs().max()) if g_pt.numel() else 0.0
        )
        return float(self.e.comm.max(torch.tensor([local], dtype=torch.float64)))

    def record(
        self,
        iteration: int,
        cost_change: float,
        step_norm: float,
        relative_decrease: float,
        linear_iterations: int,
        successful: bool,
        cost: float | None = None,
        gradient_max_norm: float | None = None,
    ) -> None:
        summary = IterationSummary(
            iteration=iteration,
            cost=self.total_cost if cost is None else cost,
            cost_change=cost_change,
            gradient_max_norm=self.gradient_max_norm if gradient_max_norm is None else gradient_max_norm,
            step_norm=step_norm,
            relative_decrease=relative_decrease,
            trust_region_radius=float(self.strategy.radius),
            linear_solver_iterations=linear_iterations,
            step_is_successful=successful,
            time=time.perf_counter() - self.start,
        )
        self.history.append(summary)
        if self.callback is not None:
            self.callback(summary)
