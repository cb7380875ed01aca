"""``bundle_adjust``: cameras and points refined together, as Ceres does it on the BAL problems."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import torch

from .._backend import threads_for_kernels
from .._checks import check_bool, check_callable, check_same_dtype_device
from ..lm import CONVERGED, Loss, SolverOptions, Status
from ..lm.implicit import wants_gradient
from ..refine.minimizer import check_solver_dtype
from .cameras import CAMERA_MODELS, CameraModel
from .comm import Communicator, DistributedCommunicator
from .implicit import CovarianceProblem, Variables, differentiable_adjustment
from .linear import LINEAR_SOLVERS, use_cpp
from .minimizer import Evaluator, IterationSummary, TrustRegionMinimizer
from .problem import build_structure
from .unknowns import SharedUnknowns

SOLVERS = tuple(LINEAR_SOLVERS)


@dataclass
class BundleAdjustmentResult:
    """What ``bundle_adjust`` found.

    Attributes:
        cameras: ``(C, num_params)`` refined cameras (fixed ones and fixed intrinsics unchanged).
        points: ``(N, 3)`` refined points.
        initial_cost, final_cost: ``0.5 * sum rho(|r|^2)`` over all observations (Ceres's cost).
        iterations: Ceres's "minimizer iterations": accepted plus rejected steps, iteration 0
            counted (the rows of ``history``); 0 when the problem was not solved.
        status: the ``torch_imgeom.lm.Status`` it stopped with; ``message`` says why.
        history: one ``IterationSummary`` per iteration (cost, cost change, gradient max norm,
            step norm, trust-region ratio and radius, linear solver iterations, time).
        num_parameters, num_residuals: of the problem solved (free parameters, active residuals).
        unobserved_cameras, unobserved_points: free-declared blocks no observation sees (unchanged).
        points_seen_once: free points with a single observation (2 residuals, 3 unknowns: kept,
            as Ceres, held by the damping).
        behind_camera: observations whose point is behind its camera at the start (not masked,
            as Ceres).
        solver: the linear solver used. time: seconds of the solve (structure to result).
        gradient_exact: with gradients attached: converged at a minimum whose every point block
            is regular (then exact for gauge-invariant losses); None without gradients.
        gauge_dimension: with gradients: the directions the backward's Schur solve left out (its
            null space: 7 without fixed cameras, the scale with one fixed camera, 0 with two).
    """

    cameras: torch.Tensor
    points: torch.Tensor
    initial_cost: float
    final_cost: float
    iterations: int
    status: Status
    message: str
    history: list[IterationSummary] = field(default_factory=list)
    num_parameters: int = 0
    num_residuals: int = 0
    unobserved_cameras: int = 0
    unobserved_points: int = 0
    points_seen_once: int = 0
    behind_camera: int = 0
    solver: str = "dense_schur"
    time: float = 0.0
    gradient_exact: bool | None = None
    gauge_dimension: int | None = None
    _covariance: CovarianceProblem | None = field(default=None, repr=False, compare=False)

    def covariance(
        self, cameras: Iterable[int] | torch.Tensor | None = None, points: Iterable[int] | torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Covariances of the chosen free cameras and points at the solution: ``(J~^T J~)^-1``'s
        diagonal blocks, Ceres's ``Covariance`` convention (``J~`` the Jacobian with the robust
        loss's correction, no residual-variance scaling), by the Schur complement.

        Args:
            cameras: indices of free, observed cameras (default: every one).
            points: indices of free, observed points (default: none).

        Returns:
            ``(camera_covariances (k, t, t), point_covariances (m, 3, 3))``, ``t`` the cameras'
            free parameters (fixed intrinsics excluded), in the order asked.

        Raises:
            ValueError: a camera or point that is fixed or unobserved, or a gauge that the fixed
                cameras do not fix (``J~^T J~`` singular: fix two cameras, or one and the scale).
        """
        if self._covariance is None:
            if self.status == Status.TOO_FEW_RESIDUALS:
                raise ValueError("covariance: this result was not solved (too few residuals)")
            raise NotImplementedError(
                "covariance: not implemented for shared_intrinsics or fixed_parameters (shared unknowns)"
            )
        return self._covariance.blocks(self.cameras.detach(), self.points.detach(), cameras, points)

    @property
    def converged(self) -> bool:
        """The solve stopped on a convergence test."""
        return self.status in CONVERGED

    @property
    def status_name(self) -> str:
        return Status(self.status).name


def _index_mask(
    fn: str, name: str, value: Iterable[int] | torch.Tensor | None, size: int, device: torch.device
) -> torch.Tensor:
    """A bool mask ``(size,)`` from None, a bool tensor or an iterable of indices."""
    mask = torch.zeros(size, dtype=torch.bool, device=device)
    if value is None:
        return mask
    if isinstance(value, torch.Tensor) and value.dtype == torch.bool:
        if tuple(value.shape) != (size,):
            raise ValueError(f"{fn}: argument '{name}' as a mask must have shape ({size},), got {tuple(value.shape)}")
        return value.to(device)
    if isinstance(value, torch.Tensor):
        if value.dtype.is_floating_point or value.dtype.is_complex:
            raise TypeError(f"{fn}: argument '{name}' must be indices or a bool mask, got a {value.dtype} tensor")
        if value.dim() != 1:
            raise ValueError(f"{fn}: argument '{name}' must be 1-D, got shape {tuple(value.shape)}")
    elif isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise TypeError(f"{fn}: argument '{name}' must be a sequence of indices or a bool mask, got {value!r}")
    else:
        value = list(value)
        if not all(isinstance(i, int) and not isinstance(i, bool) for i in value):
            raise TypeError(f"{fn}: argument '{name}' must hold int indices, got {value[:10]!r}")
    indices = torch.as_tensor(value, dtype=torch.int64)
    if indices.numel() and (int(indices.min()) < 0 or int(indices.max()) >= size):
        raise ValueError(f"{fn}: argument '{name}' has indices outside 0..{size - 1}: {indices.tolist()[:10]}")
    mask[indices.to(device)] = True
    return mask


def _check_problem(
    fn: str,
    model: CameraModel,
    cameras: torch.Tensor,
    points: torch.Tensor,
    camera_index: torch.Tensor,
    point_index: torch.Tensor,
    observations: torch.Tensor,
) -> bool:
    """Raise for a bad problem; return the solve's ``use_cpp`` (its kernels run for these tensors)."""
    for name, value, cols in (
        ("cameras", cameras, model.num_params),
        ("points", points, 3),
        ("observations", observations, 2),
    ):
        check_solver_dtype(fn, name, value)
        if value.dim() != 2 or value.shape[-1] != cols:
            raise ValueError(f"{fn}: argument '{name}' must have shape (*, {cols}), got {tuple(value.shape)}")
    check_same_dtype_device(fn, {"cameras": cameras, "points": points, "observations": observations})
    num_obs = observations.shape[0]
    indices = (
        ("camera_index", camera_index, cameras.shape[0]),
        ("point_index", point_index, points.shape[0]),
    )
    for name, idx, _ in indices:
        if not isinstance(idx, torch.Tensor) or idx.dtype != torch.int64:
            got = idx.dtype if isinstance(idx, torch.Tensor) else type(idx).__name__
            raise TypeError(f"{fn}: argument '{name}' must be an int64 tensor, got {got}")
        if tuple(idx.shape) != (num_obs,):
            raise ValueError(
                f"{fn}: argument '{name}' must have shape ({num_obs},) like 'observations', got {tuple(idx.shape)}"
            )
        if idx.device != observations.device:
            raise ValueError(f"{fn}: argument '{name}' must be on {observations.device}, got {idx.device}")
    kernel = use_cpp(points)
    values = (("observations", observations), ("cameras", cameras), ("points", points))
    if kernel:  # one pass over each tensor, where the torch twin below is about fourteen small ops
        found = torch.ops.torch_imgeom.ba_find_bad_inputs(cameras, points, observations, camera_index, point_index)
        found = found.tolist()
        first_out_of_range, first_not_finite = found[:2], [found[2:4], found[4:6], found[6:8]]
    else:
        first_out_of_range = [_first_out_of_range(idx, count) for _, idx, count in indices]
        first_not_finite = [_first_not_finite(value) for _, value in values]
    for (name, idx, count), i in zip(indices, first_out_of_range, strict=True):
        if i >= 0:
            raise ValueError(f"{fn}: observation {i} has {name} {int(idx[i])}, expected 0..{count - 1}")
    for (name, _), (row, rows) in zip(values, first_not_finite, strict=True):
        if row >= 0:
            raise ValueError(f"{fn}: {name} row {row} is not finite ({rows} such rows)")
    return kernel


def _first_out_of_range(index: torch.Tensor, count: int) -> int:
    """The first entry of ``index`` outside ``0..count-1``, or -1 (``ba_find_bad_inputs``'s twin)."""
    if index.numel() == 0 or (int(index.min()) >= 0 and int(index.max()) < count):  # the cheap test first
        return -1
    return int(((index < 0) | (index >= count)).nonzero().flatten()[0])


def _first_not_finite(value: torch.Tensor) -> tuple[int, int]:
    """``(first row with a non-finite entry or -1, how many rows have one)`` (the op's twin)."""
    if bool(torch.isfinite(value).all()):
        return -1, 0
    bad = (~torch.isfinite(value)).any(-1).nonzero().flatten()
    return int(bad[0]), bad.numel()


def bundle_adjust(
    cameras: torch.Tensor,
    points: torch.Tensor,
    camera_index: torch.Tensor,
    point_index: torch.Tensor,
    observations: torch.Tensor,
    *,
    camera_model: str | CameraModel = "bal",
    fix_intrinsics: bool = False,
    fixed_cameras: Iterable[int] | torch.Tensor | None = None,
    fixed_points: Iterable[int] | torch.Tensor | None = None,
    shared_intrinsics: torch.Tensor | None = None,
    fixed_parameters: torch.Tensor | None = None,
    solver: str = "dense_schur",
    loss: str = "trivial",
    loss_scale: float = 1.0,
    distributed: bool = False,
    process_group: object | None = None,
    callback: Callable[[IterationSummary], None] | None = None,
    options: SolverOptions | None = None,
    **overrides: Any,
) -> BundleAdjustmentResult:
    """Refine C cameras and N points from O observations together (bundle adjustment).

    Minimizes ``0.5 * sum_o rho(|project(camera[c_o], point[p_o]) - observation_o|^2)`` with
    Ceres Solver's algorithm and defaults: Levenberg-Marquardt (``TrustRegionMinimizer`` +
    ``LevenbergMarquardtStrategy``) with Jacobi column scaling, the points eliminated by the
    Schur complement, and the reduced camera system solved by dense Cholesky
    (``dense_schur``, up to a few hundred cameras) or by conjugate gradients on the implicit
    Schur complement with the Schur-Jacobi preconditioner and Ceres's stopping rule
    (``iterative_schur``). Jacobians are the analytic ones of this library's ops; the
    elimination, back substitution and Schur mat-vec run in C++ kernels (the torch path on
    other devices). See ``docs/bundle_adjustment.md``.

    Args:
        cameras: ``(C, P)`` cameras, P the camera model's parameters (BAL: ``w, t, f, k1, k2``).
        points: ``(N, 3)`` world points.
        camera_index: ``(O,)`` int64 camera of each observation.
        point_index: ``(O,)`` int64 point of each observation.
        observations: ``(O, 2)`` observed image points (pixels for BAL, normalized coordinates
            for the normalized camera).
        camera_model: ``"bal"``, ``"normalized"`` or a ``CameraModel`` instance.
        fix_intrinsics: hold every camera's intrinsics constant (BAL: ``f, k1, k2``).
        fixed_cameras: cameras held constant (indices or a bool mask), e.g. ``[0]`` for the gauge.
        fixed_points: points held constant (indices or a bool mask).
        shared_intrinsics: ``(C,)`` int64 group of each camera: cameras of one group share one
            intrinsics vector (the model's last ``num_intrinsics`` parameters, equal at the start),
            as the images of one COLMAP camera. Then ``fixed_cameras`` holds a camera's pose only
            (the group's intrinsics stay free unless fixed for the whole group).
        fixed_parameters: ``(C, P)`` bool, single parameters held constant (a column of a pose,
            e.g. COLMAP's gauge; an intrinsic such as the principal point, alike in every camera
            of a group). With either of these two, the camera-side unknowns are mapped to the
            camera blocks (``torch_imgeom.ba.unknowns``); gradients through the solution,
            ``covariance`` and ``distributed`` are not implemented there (they raise).
        solver: ``"dense_schur"``, ``"sparse_schur"`` (the camera-pair blocks of S by a sparse
            Cholesky; needs cholespy) or ``"iterative_schur"``.
        loss: ``"trivial"``, ``"huber"`` or ``"cauchy"`` on each observation's squared error.
        loss_scale: the loss's scale, in the units of the observations.
        distributed: partition the points over the ranks of ``torch.distributed`` (every rank
            calls with the whole problem; cameras are replicated, one all-reduce of the camera
            vector per PCG iteration); the result is the whole problem's on every rank.
        process_group: the group for ``distributed`` (default: the world).
        callback: called with each iteration's ``IterationSummary``.
        options: a ``torch_imgeom.lm.SolverOptions`` (Ceres's defaults when None).
        **overrides: ``SolverOptions`` fields overriding ``options`` (``max_iterations``,
            ``function_tolerance``, ``jacobi_scaling``, ``max_linear_solver_iterations``, ...).
            ``backward``: the returned ``cameras`` and ``points`` carry gradients with respect to
            ``observations``, ``cameras`` and ``points`` (their fixed entries: fixed cameras,
            fixed intrinsics, fixed points) and a tensor ``loss_scale``, by the implicit
            function theorem through the Schur complement (``"implicit"``, default, full
            Hessian; ``"gauss_newton"``: ``J^T J``); ``"none"`` detaches. Without enough fixed
            cameras the gauge makes the Hessian singular: the pseudo-inverse is used, exact for
            gauge-invariant losses (reprojections, relative poses; ``gauge_dimension``).
            ``"unroll"`` and ``distributed`` gradients raise NotImplementedError. The free
            parameters' starting values get zero gradients. The costs are floats (no gradient).
            With the implicit gradient the solution is polished by one Newton step (as in
            ``levenberg_marquardt``) and ``final_cost`` is evaluated there.

    Returns:
        ``BundleAdjustmentResult``. A problem with fewer residuals than free parameters is not
        solved: status ``TOO_FEW_RESIDUALS``, cameras and points unchanged.

    Raises:
        ValueError: bad shapes, indices out of range, non-finite observations or parameters,
            unknown solver, loss or camera model.
        TypeError: non-floating parameters, non-int64 indices, unknown options.

    Example:
        >>> import torch
        >>> from torch_imgeom.ba import bundle_adjust, synthetic_problem
        >>> problem, truth = synthetic_problem(num_cameras=4, num_points=30, seed=0, noise=0.0)
        >>> result = bundle_adjust(problem.cameras, problem.points, problem.camera_index,
        ...                        problem.point_index, problem.observations, fixed_cameras=[0])
        >>> result.converged, result.final_cost < 1e-12
        (True, True)
    """
    fn = "bundle_adjust"
    check_bool(fn, "fix_intrinsics", fix_intrinsics)
    check_bool(fn, "distributed", distributed)
    check_callable(fn, "callback", callback, optional=True)
    if not isinstance(camera_model, str) and not all(
        hasattr(camera_model, attribute) for attribute in ("num_params", "num_intrinsics", "project", "depth")
    ):
        raise TypeError(
            f"{fn}: 'camera_model' must be one of {tuple(CAMERA_MODELS)} or a CameraModel, "
            f"got {type(camera_model).__name__}"
        )
    model = (
        CAMERA_MODELS[camera_model]()
        if isinstance(camera_model, str) and camera_model in CAMERA_MODELS
        else camera_model
    )
    if isinstance(model, str):
        raise ValueError(f"{fn}: 'camera_model' must be one of {tuple(CAMERA_MODELS)} or a CameraModel, got {model!r}")
    if solver not in SOLVERS:
        raise ValueError(f"{fn}: 'solver' must be one of {SOLVERS}, got {solver!r}")
    opts = SolverOptions.merged(fn, options, overrides)
    robust, scale = Loss.from_arguments(fn, loss, loss_scale)
    if isinstance(cameras, torch.Tensor) and cameras.dtype in (torch.float32, torch.float64):
        robust.check_range(fn, cameras.dtype)
    if solver == "sparse_schur" and distributed:
        raise NotImplementedError(
            f"{fn}: solver='sparse_schur' with distributed=True is not implemented (each rank's camera pairs "
            "differ); use 'iterative_schur' on several processes"
        )
    grad_wanted = wants_gradient(opts.backward, [cameras, points, observations, scale])
    if grad_wanted and (opts.backward == "unroll" or distributed):
        raise NotImplementedError(
            f"{fn}: an input requires grad, but backward={opts.backward!r}"
            f"{' with distributed=True' if distributed else ''} is not implemented for bundle adjustment; "
            "use backward='implicit' or 'gauss_newton' (one process), or backward='none' for detached results"
        )
    kernel = _check_problem(fn, model, cameras, points, camera_index, point_index, observations)
    if fix_intrinsics and model.num_intrinsics == 0:
        raise ValueError(f"{fn}: fix_intrinsics=True, but the {model.name} has no intrinsics")
    device = cameras.device
    C, N = cameras.shape[0], points.shape[0]
    camera_fixed = _index_mask(fn, "fixed_cameras", fixed_cameras, C, device)
    point_fixed = _index_mask(fn, "fixed_points", fixed_points, N, device)
    tangent = model.num_params - (model.num_intrinsics if fix_intrinsics else 0)
    sharing = shared_intrinsics is not None or fixed_parameters is not None
    if sharing:
        if grad_wanted or distributed:
            raise NotImplementedError(
                f"{fn}: with shared_intrinsics or fixed_parameters, "
                f"{'gradients through the solution' if grad_wanted else 'distributed=True'} are not implemented; "
                "pass inputs without requires_grad (or backward='none'), on one process"
            )
        column_fixed, groups = _column_constraints(
            fn, model, cameras, camera_fixed, fix_intrinsics, shared_intrinsics, fixed_parameters
        )
        camera_fixed = column_fixed.all(-1)  # the block kernels' fixed cameras: nothing free
        # the blocks hold the columns some camera frees (COLMAP's principal points are in none)
        columns = (~column_fixed).any(0).nonzero().squeeze(-1)
        if columns.numel() == 0:  # every camera constant: no camera block at all (nc stays positive)
            columns = torch.arange(model.num_params, device=device)
        tangent = columns.numel()
    comm: Communicator = DistributedCommunicator(process_group) if distributed else Communicator()

    import time

    start = time.perf_counter()
    with torch.no_grad(), threads_for_kernels(kernel):
        # Global facts first (every rank has the whole problem): what is observed at all.
        whole = build_structure(C, N, camera_index, point_index, camera_fixed, point_fixed, tangent, kernel=kernel)
        if comm.world_size > 1:  # this rank's points (contiguous blocks), and every camera any rank sees
            owner = torch.arange(N, device=device) * comm.world_size // max(N, 1)
            owned = owner == comm.rank
            local = owned[point_index]
            seen_cameras = torch.bincount(camera_index, minlength=C) > 0
            local_index = camera_index[local], point_index[local]
            structure = build_structure(
                C, N, *local_index, camera_fixed, point_fixed | ~owned, tangent, seen_cameras, kernel=kernel
            )
            local_observations = *local_index, observations[local]
        else:  # one process: the whole problem (the same structure, built once)
            structure = whole
            local_observations = camera_index, point_index, observations
        unknowns = _shared_unknowns(structure, column_fixed, groups, model.num_intrinsics, columns) if sharing else None
        evaluator = Evaluator(model, structure, *local_observations, robust, comm, unknowns)
        result = BundleAdjustmentResult(
            cameras=cameras,  # the solution's, or copies (not solved)
            points=points,
            initial_cost=0.0,
            final_cost=0.0,
            iterations=0,
            status=Status.RUNNING,
            message="",
            num_parameters=(
                unknowns.size + 3 * whole.num_free_points if unknowns is not None else whole.num_parameters
            ),
            num_residuals=whole.num_residuals,
            unobserved_cameras=whole.unobserved_cameras,
            unobserved_points=whole.unobserved_points,
            points_seen_once=whole.points_seen_once,
            behind_camera=_behind(model, cameras, points, camera_index, point_index, kernel),
            solver=solver,
        )
        if whole.num_residuals < result.num_parameters:
            cost = evaluator.cost(cameras, points)[1]
            result.initial_cost = result.final_cost = cost
            result.status = Status.TOO_FEW_RESIDUALS
            result.cameras, result.points = cameras.clone(), points.clone()
            result.message = (
                f"underdetermined: {result.num_parameters} free parameters, {whole.num_residuals} residuals; not solved"
            )
            result.time = time.perf_counter() - start
            return result
        outcome = TrustRegionMinimizer(evaluator, opts, solver, callback, kernel).minimize(cameras, points)
        final_points = outcome.points
        if comm.world_size > 1:  # every rank returns the whole problem
            final_points = comm.sum(torch.where(owned.unsqueeze(-1), outcome.points, torch.zeros_like(points)))
    if sharing:  # cameras no observation sees take their group's refined intrinsics
        outcome.cameras = _spread_intrinsics(outcome.cameras, groups, structure.camera_slot, model.num_intrinsics)
    result.cameras, result.points = outcome.cameras, final_points
    result.initial_cost, result.final_cost = outcome.initial_cost, outcome.final_cost
    result.status, result.message, result.history = outcome.status, outcome.message, outcome.history
    result.iterations = len(outcome.history)
    result.time = time.perf_counter() - start
    if sharing:
        return result  # covariance() raises: shared unknowns are not implemented there
    variables = Variables.of_structure(whole)
    result._covariance = CovarianceProblem(
        model, variables, camera_index, point_index, robust, cameras.detach(), points.detach(), observations.detach()
    )
    if grad_wanted and result.status != Status.TOO_FEW_RESIDUALS:
        solution = differentiable_adjustment(
            model,
            opts.backward,
            variables,
            camera_index,
            point_index,
            robust,
            scale,
            cameras,
            points,
            observations,
            result.cameras,
            result.points,
            outcome.status in CONVERGED,
        )
        result.cameras, result.points = solution.cameras, solution.points
        result.gradient_exact, result.gauge_dimension = solution.gradient_exact, solution.gauge_dimension
        if opts.backward == "implicit":
            result.final_cost = solution.final_cost
    result.time = time.perf_counter() - start
    return result


def _behind(
    model: CameraModel,
    cameras: torch.Tensor,
    points: torch.Tensor,
    camera_index: torch.Tensor,
    point_index: torch.Tensor,
    kernel: bool,
) -> int:
    """Observations whose point is behind its camera (the model's own depth, ``<= 0``); with
    ``kernel`` (the solve's ``use_cpp``) in one C++ pass for a model with a ``depth_sign``."""
    sign = getattr(model, "depth_sign", None)
    if kernel and sign is not None:
        return int(torch.ops.torch_imgeom.ba_count_behind(cameras, points, camera_index, point_index, float(sign)))
    observed = cameras.index_select(0, camera_index), points.index_select(0, point_index)
    return int((model.depth(*observed) <= 0).sum())


def bundle_adjust_bal(problem: Any, **kwargs: Any) -> BundleAdjustmentResult:
    """``bundle_adjust`` of a ``torch_imgeom.bal.BALProblem`` (BAL camera model).

    Args:
        problem: the loaded problem (``torch_imgeom.bal.load_bal``).
        **kwargs: as ``bundle_adjust``.

    Returns:
        The ``BundleAdjustmentResult``.
    """
    from ..bal import BALProblem

    if not isinstance(problem, BALProblem):
        hint = " (a path: load it with torch_imgeom.bal.load_bal first)" if isinstance(problem, str) else ""
        raise TypeError(
            f"bundle_adjust_bal: argument 'problem' must be a BALProblem, got {type(problem).__name__}{hint}"
        )
    return bundle_adjust(
        problem.cameras, problem.points, problem.camera_index, problem.point_index, problem.observations, **kwargs
    )


def _column_constraints(
    fn: str,
    model: CameraModel,
    cameras: torch.Tensor,
    camera_fixed: torch.Tensor,
    fix_intrinsics: bool,
    shared_intrinsics: torch.Tensor | None,
    fixed_parameters: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(column_fixed (C, P) bool, groups (C,) int64)`` checked: a group's intrinsics are equal
    and fixed alike in each of its cameras."""
    C, P, ni = cameras.shape[0], model.num_params, model.num_intrinsics
    device = cameras.device
    if shared_intrinsics is None:
        groups = torch.arange(C, device=device)
    else:
        _check_typed(fn, "shared_intrinsics", shared_intrinsics, torch.int64, (C,), "(one group per camera)")
        if ni == 0:
            raise ValueError(f"{fn}: shared_intrinsics given, but the {model.name} has no intrinsics")
        groups = torch.unique(shared_intrinsics.to(device), return_inverse=True)[1]
    if fixed_parameters is None:
        column_fixed = torch.zeros(C, P, dtype=torch.bool, device=device)
    else:
        _check_typed(fn, "fixed_parameters", fixed_parameters, torch.bool, (C, P), "like 'cameras'")
        column_fixed = fixed_parameters.to(device).clone()
    intrinsic = torch.arange(P, device=device) >= P - ni
    column_fixed |= camera_fixed[:, None] & ~intrinsic  # a fixed camera: its pose (intrinsics: the group's)
    if fix_intrinsics:
        column_fixed |= intrinsic
    if shared_intrinsics is not None:
        lead = _group_first(groups, torch.arange(C, device=device), C)[groups]
        differs = (cameras[:, P - ni :] != cameras[lead, P - ni :]).any(-1)
        if bool(differs.any()):
            c = int(differs.nonzero()[0])
            raise ValueError(
                f"{fn}: cameras {int(lead[c])} and {c} share intrinsics (shared_intrinsics) but their "
                f"intrinsics differ: {cameras[int(lead[c]), P - ni :].tolist()} vs {cameras[c, P - ni :].tolist()}"
            )
        unlike = (column_fixed[:, P - ni :] != column_fixed[lead, P - ni :]).any(-1)
        if bool(unlike.any()):
            c = int(unlike.nonzero()[0])
            raise ValueError(
                f"{fn}: cameras {int(lead[c])} and {c} share intrinsics but fixed_parameters fixes "
                "different intrinsics in them; fix an intrinsic in every camera of its group or in none"
            )
    return column_fixed, groups


def _check_typed(fn: str, name: str, value: object, dtype: torch.dtype, shape: tuple[int, ...], why: str) -> None:
    """A TypeError unless ``value`` is a tensor of ``dtype``, a ValueError unless of ``shape``."""
    kind = {torch.int64: "an int64", torch.bool: "a bool"}[dtype]
    if not isinstance(value, torch.Tensor) or value.dtype != dtype:
        got = value.dtype if isinstance(value, torch.Tensor) else type(value).__name__
        raise TypeError(f"{fn}: argument '{name}' must be {kind} tensor, got {got}")
    if tuple(value.shape) != shape:
        shown = f"({shape[0]},)" if len(shape) == 1 else str(shape)
        raise ValueError(f"{fn}: argument '{name}' must have shape {shown} {why}, got {tuple(value.shape)}")


def _shared_unknowns(
    structure: Any, column_fixed: torch.Tensor, groups: torch.Tensor, ni: int, columns: torch.Tensor
) -> SharedUnknowns:
    """The unknowns of the free cameras' columns (``columns`` of the blocks): a pose column its own,
    an intrinsic column its group's; blocks as COLMAP's Ceres problem (a rotation, a translation,
    a group's intrinsics)."""
    C, P = column_fixed.shape
    device = column_fixed.device
    rows = (structure.camera_slot >= 0).nonzero().squeeze(-1)  # slot order
    column = torch.arange(P, device=device)
    intrinsic = column >= P - ni
    # one key per unknown: (camera, column) for a pose column, (group, column) after them for an intrinsic
    key = torch.where(
        intrinsic, C * P + groups[:, None] * P + column, torch.arange(C, device=device)[:, None] * P + column
    )
    valid = ~column_fixed[rows]
    keys, index = torch.unique(key[rows][valid], return_inverse=True)
    column_unknown = torch.full((rows.numel(), P), -1, dtype=torch.int64, device=device)
    column_unknown[valid] = index
    # Ceres's parameter blocks as COLMAP declares them: a rotation, a translation, an intrinsics vector
    block_key = torch.where(keys < C * P, (keys // P) * 2 + (keys % P) // 3, 2 * C + (keys - C * P) // P)
    unknown_block = torch.unique(block_key, return_inverse=True)[1]
    # |x|^2: each free camera's pose with a free column, each group's intrinsics once
    pose_free = (valid & ~intrinsic).any(-1)
    pose_cells = (rows[pose_free][:, None] * P + column[~intrinsic]).reshape(-1)
    intr_free = (valid & intrinsic).any(-1)
    lead = _group_first(groups, rows[intr_free], C)
    leads = lead[lead < C]
    intr_cells = (leads[:, None] * P + column[intrinsic]).reshape(-1)
    return SharedUnknowns(column_unknown[:, columns], unknown_block, torch.cat([pose_cells, intr_cells]), columns)


def _group_first(groups: torch.Tensor, members: torch.Tensor, C: int) -> torch.Tensor:
    """Per group (``groups (C,)`` numbered from 0), its smallest camera among ``members``; ``C``
    for a group with none."""
    first = torch.full((int(groups.max()) + 1 if C else 0,), C, dtype=torch.int64, device=groups.device)
    return first.scatter_reduce_(0, groups[members], members, "amin")


def _spread_intrinsics(cameras: torch.Tensor, groups: torch.Tensor, camera_slot: torch.Tensor, ni: int) -> torch.Tensor:
    """Every camera of a group gets the intrinsics of its group's first free camera (which the
    solver moved; cameras without observations were not in the solve)."""
    if ni == 0:
        return cameras
    C = cameras.shape[0]
    first = _group_first(groups, (camera_slot >= 0).nonzero().squeeze(-1), C)[groups]
    lead = torch.where(first < C, first, torch.arange(C, device=cameras.device))
    out = cameras.clone()
    out[:, -ni:] = cameras[lead, -ni:]
    return out
