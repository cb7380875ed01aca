"""Gradients through the solvers (issue 18), generated over solver x loss x backend.

Each solver of ``SOLVERS`` declares its problems once: how to solve them, which inputs are
differentiable, and its cost as a ``CostModel``, with which the finite differences' solutions
are polished to machine precision by Newton steps on the full Hessian (the solver itself stops
with x accurate to about sqrt(eps): a difference quotient of those is noise). A new solver is
one entry here.
"""

import re
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

import torch_imgeom
from torch_imgeom import cameras
from torch_imgeom.ba import bundle_adjust, synthetic_problem
from torch_imgeom.ba.cameras import BALCamera
from torch_imgeom.ba.implicit import Problem as BAProblem
from torch_imgeom.ba.implicit import Variables
from torch_imgeom.lm import Loss, SolverOptions, Status
from torch_imgeom.lm.implicit import CostModel, gradient_and_hessian
from torch_imgeom.refine import levenberg_marquardt, refine_homography, refine_pose
from torch_imgeom.refine.camera_pose import _differentiable_residuals, intrinsic_columns
from torch_imgeom.refine.homography import _homography_residuals
from torch_imgeom.refine.pose import _CPP_OPTIONS, _LOSS_CODES, _pose_hessian, _pose_residuals, _rows_of_points

F64 = torch.float64
TIGHT = {"function_tolerance": 1e-300, "gradient_tolerance": 1e-14, "parameter_tolerance": 1e-14, "max_iterations": 100}
BACKENDS = ["torch", *(["cpp"] if torch_imgeom.has_cpp_extension() else [])]
LOSSES = ["trivial", "huber", "cauchy"]
SCALE = 0.012  # the robust losses' scale: about the residuals' size, so both Huber branches are used


def polish(model, x, steps=3):
    """Newton steps on the full Hessian: x to machine precision (from the solver's ~sqrt(eps))."""
    index = torch.arange(x.shape[0])
    for _ in range(steps):
        _, g, H = gradient_and_hessian("polish", model, x, index)
        x = x - torch.linalg.solve(H, g)
    return x


def pose_data(B=3, N=10, noise=0.01, seed=0):
    g = torch.Generator().manual_seed(seed)
    omega = 0.3 * torch.randn(B, 3, generator=g, dtype=F64)
    t = 0.5 * torch.randn(B, 3, generator=g, dtype=F64)
    cam = torch.randn(B, N, 3, generator=g, dtype=F64) * torch.tensor([1.0, 1.0, 0.5], dtype=F64)
    cam[..., 2] += 5.0
    R = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    X = ((cam - t[:, None]).unsqueeze(-2) @ R[:, None]).squeeze(-2)
    x = cam[..., :2] / cam[..., 2:] + noise * torch.randn(B, N, 2, generator=g, dtype=F64)
    start = torch.cat([omega + 0.05 * torch.randn(B, 3, generator=g, dtype=F64), t + 0.1], -1)
    weights = 0.5 + torch.rand(B, N, generator=g, dtype=F64)
    return start, {"X": X, "x": x, "weights": weights}


def homography_data(B=3, N=10, noise=0.01, seed=0):
    g = torch.Generator().manual_seed(seed)
    H = torch.eye(3, dtype=F64) + 0.2 * torch.randn(B, 3, 3, generator=g, dtype=F64)
    H[:, 2, :2] *= 0.2
    x1 = 2.0 * torch.rand(B, N, 2, generator=g, dtype=F64) - 1.0
    x2 = torch_imgeom.apply_homography(H[:, None], torch.cat([x1, torch.ones(B, N, 1, dtype=F64)], -1))
    x2 = x2 + noise * torch.randn(x2.shape, generator=g, dtype=F64)
    return H + 0.03 * torch.randn(B, 3, 3, generator=g, dtype=F64), {"x1": x1, "x2": x2}


def curve_data(B=3, M=12, seed=0):
    """Fit y = a exp(b s) + c: the user's residual with parameters (the samples s and targets y)."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0.0, 1.0, M, dtype=F64).expand(B, M).contiguous()
    truth = torch.tensor([1.0, -0.7, 0.3], dtype=F64) + 0.1 * torch.randn(B, 3, generator=g, dtype=F64)
    y = truth[:, :1] * torch.exp(truth[:, 1:2] * s) + truth[:, 2:] + 0.02 * torch.randn(B, M, generator=g, dtype=F64)
    return truth + 0.2, {"s": s, "y": y}


def curve_residuals(s, y):
    def residuals(p, index):
        e = torch.exp(p[:, 1:2] * s[index])
        r = p[:, :1] * e + p[:, 2:] - y[index]
        J = torch.stack([e, p[:, :1] * s[index] * e, torch.ones_like(e)], dim=-1)
        return r, J

    return residuals


@dataclass
class Solver:
    """One solver under test: solve(start, data, loss, **options) -> (result, output (B, k)) and
    the cost model (for polishing) of given data; ``output`` is what the gradient is taken of."""

    name: str
    make: object
    solve: object
    model: object
    coordinates: object  # result -> the solver's coordinates x (B, P)
    output: object  # coordinates -> the returned tensor whose gradient is checked
    # the difference step: the robust losses bend on the scale of SCALE, so a larger step's truncation
    # shows; inputs in pixels (values ~500) need a larger one (per input: a dict), their solutions'
    # rounding is ~1e-12
    fd_step: float | dict = 1e-7


def _pose_solve(start, d, loss, **kw):
    return refine_pose(
        start[:, :3],
        start[:, 3:],
        d["X"],
        d["x"],
        weights=d["weights"],
        loss=loss,
        loss_scale=d.get("loss_scale", SCALE),
        **kw,
    )


def _pose_model(d, loss):
    keep = d["weights"]
    return CostModel(
        _pose_residuals(d["X"], d["x"], keep), _rows_of_points(keep), Loss(loss, SCALE), d.get("loss_scale"), 2, ()
    )


def _homography_solve(start, d, loss, **kw):
    return refine_homography(start, d["x1"], d["x2"], loss=loss, loss_scale=SCALE, **kw)


def _homography_model(d, loss):
    return CostModel(_homography_residuals(d["x1"], d["x2"], None), None, Loss(loss, SCALE), None, 2, ())


def _curve_solve(start, d, loss, **kw):
    return levenberg_marquardt(
        curve_residuals(d["s"], d["y"]), start, params=[d["s"], d["y"]], indexed=True, loss=loss, loss_scale=SCALE, **kw
    )


def _curve_model(d, loss):
    fn = curve_residuals(d["s"], d["y"])
    return CostModel(lambda p, index: fn(p, index)[0], None, Loss(loss, SCALE), None, 1, ())


PIXEL_SCALE = 1.2  # the robust scale of the pixel problems: about their residuals


def camera_pose_data(B=3, N=12, seed=0):
    """Pose problems in pixels under an OPENCV camera (focal lengths and distortion refined too)."""
    start, d = pose_data(B, N, noise=0.0, seed=seed)
    params = torch.tensor([500.0, 505.0, 320.0, 240.0, -0.05, 0.01, 1e-3, -1e-3], dtype=F64)
    g = torch.Generator().manual_seed(seed + 1)
    camera_point = torch_imgeom.rotate_angle_axis(start[:, None, :3], d["X"]) + start[:, None, 3:]
    x = cameras.OPENCV.project(params, camera_point) + torch.randn(B, N, 2, generator=g, dtype=F64)
    free = intrinsic_columns(cameras.OPENCV, True, False, True)
    unknowns = torch.cat(
        [start - torch.cat([0.02 * torch.ones(3), 0.05 * torch.ones(3)]).to(F64), params[free].expand(B, -1)], -1
    )
    return unknowns, {"X": d["X"], "x": x, "weights": d["weights"], "camera_params": params.expand(B, -1).clone()}


def _camera_pose_solve(start, d, loss, **kw):
    return refine_pose(
        start[:, :3],
        start[:, 3:6],
        d["X"],
        d["x"],
        weights=d["weights"],
        camera_model="OPENCV",
        camera_params=d["camera_params"],
        refine_focal_length=True,
        refine_extra_params=True,
        loss=loss,
        loss_scale=PIXEL_SCALE,
        **kw,
    )


def _camera_pose_model(d, loss):
    free = torch.tensor(intrinsic_columns(cameras.OPENCV, True, False, True))
    residuals = _differentiable_residuals(cameras.OPENCV, d["camera_params"], free, d["X"], d["x"], d["weights"])
    return CostModel(residuals, _rows_of_points(d["weights"]), Loss(loss, PIXEL_SCALE), None, 2, ())


SOLVERS = [
    Solver("refine_pose", pose_data, _pose_solve, _pose_model, lambda r: r.x, lambda x: x),
    Solver(
        "refine_pose_camera_model",
        camera_pose_data,
        _camera_pose_solve,
        _camera_pose_model,
        lambda r: r.x,
        lambda x: x,
        fd_step={"camera_params": 1e-5, "x": 1e-5},
    ),
    Solver(
        "refine_homography",
        homography_data,
        _homography_solve,
        _homography_model,
        lambda r: r.x,
        lambda v: torch_imgeom.deparameterize_homogeneous(v),
    ),
    Solver("levenberg_marquardt", curve_data, _curve_solve, _curve_model, lambda r: r.x, lambda x: x),
]
SOLVER_IDS = [s.name for s in SOLVERS]


def _cases():
    for solver in SOLVERS:
        for backend in BACKENDS if solver.name == "refine_pose" else ["torch"]:
            for loss in LOSSES:
                yield pytest.param(solver, backend, loss, id=f"{solver.name}-{backend}-{loss}")


@pytest.mark.heavy
@pytest.mark.parametrize(("solver", "backend", "loss"), list(_cases()))
def test_gradient_equals_finite_differences_of_polished_solutions(solver, backend, loss):
    start, data = solver.make()
    if solver.name == "refine_pose" and loss != "trivial":
        data["loss_scale"] = torch.tensor(SCALE, dtype=F64)
    live = {k: v.clone().requires_grad_(True) for k, v in data.items()}
    with torch_imgeom.use_backend(backend):
        result = solver.solve(start, live, loss, **TIGHT)
        out = solver.output(solver.coordinates(result))
        assert result.gradient_exact is not None and bool(result.gradient_exact.all()), result.status_names()
        v = torch.randn(out.shape, dtype=F64, generator=torch.Generator().manual_seed(1))
        (out * v).sum().backward()

        def value(d):
            with torch.no_grad():
                x = solver.coordinates(solver.solve(start, d, loss, **TIGHT))
            return (solver.output(polish(solver.model(d, loss), x)) * v).sum()

        steps = solver.fd_step if isinstance(solver.fd_step, dict) else {}
        for name, base in data.items():
            eps = steps.get(name, 1e-7) if steps else solver.fd_step
            direction = torch.randn(base.shape, dtype=F64, generator=torch.Generator().manual_seed(2))
            up = value({**data, name: base + eps * direction})
            down = value({**data, name: base - eps * direction})
            numeric = (up - down) / (2 * eps)
            analytic = (live[name].grad * direction).sum()
            assert abs(float(numeric - analytic)) <= 1e-6 * abs(float(analytic)) + 1e-9, (name, numeric, analytic)


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_through_refine_pose(backend):
    """gradcheck's own finite differences, of solutions polished to machine precision."""
    start, data = pose_data(B=2, N=6)

    def solution(x, X, weights):
        d = {"X": X, "x": x, "weights": weights}
        r = _pose_solve(start, d, "huber", **TIGHT)
        with torch.no_grad():
            polished = polish(_pose_model({k: v.detach() for k, v in d.items()}, "huber"), r.x.detach())
        return r.x + (polished - r.x.detach())  # the polished value, the solver's gradient

    inputs = tuple(data[k].clone().requires_grad_(True) for k in ("x", "X", "weights"))
    with torch_imgeom.use_backend(backend):
        assert torch.autograd.gradcheck(solution, inputs, eps=1e-7, atol=1e-6, rtol=1e-5, fast_mode=True)


def test_costs_gradients_are_the_envelope_theorem_s():
    """d final_cost / d theta = dF/dtheta at x* (finite differences of the polished cost)."""
    start, data = pose_data()
    live = {k: v.clone().requires_grad_(True) for k, v in data.items()}
    result = _pose_solve(start, live, "cauchy", **TIGHT)
    (result.final_cost.sum() + 2.0 * result.initial_cost.sum()).backward()
    eps = 1e-7
    direction = torch.randn(data["x"].shape, dtype=F64, generator=torch.Generator().manual_seed(3))

    def costs(x):
        d = {**data, "x": x}
        model = _pose_model(d, "cauchy")
        with torch.no_grad():
            solved = polish(model, _pose_solve(start, d, "cauchy", **TIGHT).x)
        index = torch.arange(start.shape[0])
        return model.cost(solved, index).sum() + 2.0 * model.cost(start, index).sum()

    numeric = (costs(data["x"] + eps * direction) - costs(data["x"] - eps * direction)) / (2 * eps)
    analytic = (live["x"].grad * direction).sum()
    assert abs(float(numeric - analytic)) <= 1e-6 * abs(float(analytic))


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_starting_point_gets_a_zero_gradient_and_none_detaches(backend):
    start, data = pose_data()
    omega, t = start[:, :3].clone().requires_grad_(True), start[:, 3:].clone().requires_grad_(True)
    x = data["x"].clone().requires_grad_(True)
    with torch_imgeom.use_backend(backend):
        result = refine_pose(omega, t, data["X"], x)
        result.omega.sum().backward()
        assert torch.equal(omega.grad, torch.zeros_like(omega)) and torch.equal(t.grad, torch.zeros_like(t))
        assert x.grad.abs().max() > 0
        # Only the start requires grad: the graph still runs, and the gradient is zero.
        omega.grad = None
        refine_pose(omega, t, data["X"], data["x"]).t.sum().backward()
        assert torch.equal(omega.grad, torch.zeros_like(omega))
        detached = refine_pose(omega, t, data["X"], x, backward="none")
        assert not detached.x.requires_grad and not detached.final_cost.requires_grad
        assert detached.gradient_exact is None
        with torch.no_grad():
            assert not refine_pose(omega, t, data["X"], x).omega.requires_grad


@pytest.mark.parametrize("loss", LOSSES)
def test_gauss_newton_equals_implicit_at_zero_residual_and_differs_otherwise(loss):
    for noise, same in ((0.0, True), (0.01, False)):
        start, data = pose_data(noise=noise)
        grads = {}
        for mode in ("implicit", "gauss_newton"):
            x = data["x"].clone().requires_grad_(True)
            result = refine_pose(
                start[:, :3], start[:, 3:], data["X"], x, loss=loss, loss_scale=SCALE, backward=mode, **TIGHT
            )
            result.x.sum().backward()
            grads[mode] = x.grad
            assert result.gradient_exact.all() == (mode == "implicit")
        difference = float((grads["implicit"] - grads["gauss_newton"]).norm() / grads["implicit"].norm())
        if same:
            assert difference < 1e-7
        else:
            assert difference > 1e-4


def test_unroll_agrees_with_implicit_after_convergence():
    start, data = homography_data()
    grads = {}
    for mode in ("implicit", "unroll"):
        x2 = data["x2"].clone().requires_grad_(True)
        result = refine_homography(start, data["x1"], x2, backward=mode, **TIGHT)
        result.H.square().sum().backward()
        grads[mode] = x2.grad
    assert torch.allclose(grads["unroll"], grads["implicit"], rtol=1e-6, atol=1e-9)


def test_a_tensor_reaching_the_residuals_unnamed_raises():
    start, data = curve_data()
    y = data["y"].clone().requires_grad_(True)
    with pytest.raises(ValueError, match=r"not in 'params' \(shape \(3, 12\), torch.float64\)"):
        levenberg_marquardt(curve_residuals(data["s"], y), start, indexed=True)
    # Named: fine; detached explicitly: fine.
    assert levenberg_marquardt(curve_residuals(data["s"], y), start, indexed=True, params=[y]).x.requires_grad
    assert not levenberg_marquardt(curve_residuals(data["s"], y), start, indexed=True, backward="none").x.requires_grad


def test_residuals_that_autograd_cannot_differentiate_raise_at_once():
    start, data = curve_data()
    y = data["y"].clone().requires_grad_(True)
    fn = curve_residuals(data["s"], y)

    def detached(p, index):
        r, J = fn(p.detach(), index)
        return r.detach(), J

    with pytest.raises(ValueError, match="do not depend on x through autograd"):
        levenberg_marquardt(detached, start, indexed=True, params=[y])


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_problems_get_zero_gradients_and_leave_the_batch_alone(backend):
    start, data = pose_data(B=4)
    x = data["x"].clone()
    x[1] = torch.nan  # problem 1: nan observations
    mask = torch.ones(4, 10, dtype=torch.bool)
    mask[2] = False  # problem 2: every point removed
    x[3, 0] = torch.nan  # problem 3: its nan point is masked out: a good problem
    mask[3, 0] = False
    x = x.requires_grad_(True)
    weights = data["weights"].clone().requires_grad_(True)
    with torch_imgeom.use_backend(backend):
        result = refine_pose(
            start[:, :3],
            start[:, 3:],
            data["X"],
            x,
            mask=mask,
            weights=weights,
            loss="huber",
            loss_scale=SCALE,
            **TIGHT,
        )
        assert result.status[1] == Status.NUMERICAL_FAILURE and result.status[2] == Status.TOO_FEW_RESIDUALS
        result.x.sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(weights.grad).all()
    assert torch.equal(x.grad[1:3], torch.zeros_like(x.grad[1:3]))
    assert torch.equal(x.grad[3, 0], torch.zeros(2, dtype=F64)) and float(weights.grad[3, 0]) == 0.0
    assert result.gradient_exact.tolist() == [True, False, False, True]
    # The good problems' gradients are those of each alone.
    for b in (0, 3):
        xb = data["x"][b : b + 1].clone().requires_grad_(True)
        alone = refine_pose(
            start[b : b + 1, :3],
            start[b : b + 1, 3:],
            data["X"][b : b + 1],
            xb,
            mask=mask[b : b + 1],
            weights=data["weights"][b : b + 1],
            loss="huber",
            loss_scale=SCALE,
            **TIGHT,
        )
        alone.x.sum().backward()
        kept = mask[b]
        assert torch.allclose(x.grad[b][kept], xb.grad[0][kept], rtol=1e-7, atol=1e-9)


def test_an_unconverged_problem_gets_a_finite_gradient_not_reported_exact():
    start, data = pose_data()
    x = data["x"].clone().requires_grad_(True)
    result = refine_pose(start[:, :3], start[:, 3:], data["X"], x, max_iterations=1)
    assert (result.status == Status.MAX_ITERATIONS).all()
    result.x.sum().backward()
    assert torch.isfinite(x.grad).all() and not result.gradient_exact.any()


def test_covariance_is_the_inverse_gauss_newton_matrix_of_the_weighted_jacobian():
    start, data = pose_data()
    result = _pose_solve(start, data, "trivial", **TIGHT)
    cov = result.covariance()
    for b in range(start.shape[0]):

        def weighted(p, b=b):
            r = torch_imgeom.project_points_normalized(p[:3], p[3:], data["X"][b]) - data["x"][b]
            return (r * data["weights"][b, :, None]).flatten()

        J = torch.func.jacrev(weighted)(result.x[b])
        assert torch.allclose(cov[b], torch.linalg.inv(J.T @ J), rtol=1e-9, atol=1e-12)
    # A rank-deficient problem (all points at one place) gets nan, the others are unaffected.
    X = data["X"].clone()
    X[0] = X[0, :1]
    cov2 = refine_pose(start[:, :3], start[:, 3:], X, data["x"], max_iterations=5).covariance()
    assert torch.isnan(cov2[0]).all() and torch.isfinite(cov2[1:]).all()


BA_TIGHT = {
    "function_tolerance": 1e-300,
    "gradient_tolerance": 1e-300,
    "parameter_tolerance": 1e-300,
    "max_iterations": 100,
}


@pytest.fixture(scope="module")
def ba_problem():
    problem, _ = synthetic_problem(num_cameras=4, num_points=25, seed=0, noise=0.5)
    return problem


def _ba_polished(problem, observations, cameras, fixed, fix_intrinsics, loss):
    """A bundle adjustment's solution polished by dense Newton steps (least squares: the gauge)."""
    with torch.no_grad():
        result = bundle_adjust(
            cameras,
            problem.points,
            problem.camera_index,
            problem.point_index,
            observations,
            fixed_cameras=fixed,
            fix_intrinsics=fix_intrinsics,
            loss=loss,
            loss_scale=2.0,
            **BA_TIGHT,
        )
    C, N = cameras.shape[0], problem.points.shape[0]
    free = torch.ones(C, dtype=torch.bool)
    free[fixed] = False
    free_c = free.nonzero().squeeze(-1)
    slot = torch.full((C,), -1)
    slot[free_c] = torch.arange(free_c.numel())
    variables = Variables(free_c, torch.arange(N), 6 if fix_intrinsics else 9, slot, torch.arange(N))
    ba = BAProblem(
        BALCamera(),
        variables,
        problem.camera_index,
        problem.point_index,
        Loss(loss, 2.0),
        None,
        cameras,
        problem.points,
        observations,
    )
    xc, xp = variables.extract(result.cameras, result.points)
    z = torch.cat([xc.flatten(), xp.flatten()])

    def cost(z):
        return ba.cost(z[: xc.numel()].reshape(xc.shape), z[xc.numel() :].reshape(xp.shape))

    for _ in range(3):
        g, H = torch.func.grad(cost)(z), torch.func.hessian(cost)(z)
        z = z - torch.linalg.lstsq(H, g[:, None], rcond=1e-10, driver="gelsd").solution[:, 0]
    assert torch.func.grad(cost)(z).abs().max() < 1e-9
    return variables.assemble(
        z[: xc.numel()].reshape(xc.shape), z[xc.numel() :].reshape(xp.shape), cameras, problem.points
    )


@pytest.mark.parametrize("loss", ["trivial", "huber"])
@pytest.mark.parametrize(("fixed", "fix_intrinsics", "gauge"), [([0, 1], True, 0), ([], False, 7)])
def test_bundle_adjust_gradient_equals_finite_differences(ba_problem, loss, fixed, fix_intrinsics, gauge):
    """Two fixed cameras: a regular system, wrt observations and the (fixed) intrinsics. None fixed:
    the 7-dimensional gauge, for a gauge-invariant loss (the solution's reprojections)."""
    problem = ba_problem
    weights = torch.randn(problem.observations.shape, dtype=F64, generator=torch.Generator().manual_seed(5))

    def reprojections(cameras, points):
        return (BALCamera().project(cameras[problem.camera_index], points[problem.point_index]) * weights).sum()

    obs = problem.observations.clone().requires_grad_(True)
    cams = problem.cameras.clone().requires_grad_(True)
    result = bundle_adjust(
        cams,
        problem.points,
        problem.camera_index,
        problem.point_index,
        obs,
        fixed_cameras=fixed,
        fix_intrinsics=fix_intrinsics,
        loss=loss,
        loss_scale=2.0,
        **BA_TIGHT,
    )
    assert result.gradient_exact and result.gauge_dimension == gauge
    reprojections(result.cameras, result.points).backward()
    eps = 1e-6
    g = torch.Generator().manual_seed(6)
    directions = {"observations": torch.randn(obs.shape, dtype=F64, generator=g)}
    if fix_intrinsics:
        d = torch.zeros_like(cams)
        d[:, 6:] = torch.randn(cams.shape[0], 3, dtype=F64, generator=g) * torch.tensor([1.0, 1e-3, 1e-5], dtype=F64)
        directions["cameras"] = d
    for name, d in directions.items():
        base = {"observations": problem.observations, "cameras": problem.cameras}

        def value(sign, name=name, d=d, base=base):
            data = {**base, name: base[name] + sign * eps * d}
            return reprojections(
                *_ba_polished(problem, data["observations"], data["cameras"], fixed, fix_intrinsics, loss)
            )

        numeric = (value(1) - value(-1)) / (2 * eps)
        analytic = ((obs if name == "observations" else cams).grad * d).sum()
        assert abs(float(numeric - analytic)) <= 1e-6 * abs(float(analytic)), (name, numeric, analytic)
    # The free cameras' starting values (and the points') get zero gradients.
    free = torch.ones(cams.shape[0], dtype=torch.bool)
    free[fixed] = False
    assert torch.equal(
        cams.grad[free, : (6 if fix_intrinsics else 9)], torch.zeros_like(cams.grad[free, : 6 if fix_intrinsics else 9])
    )


def test_bundle_adjust_modes(ba_problem):
    problem = ba_problem
    args = (problem.cameras, problem.points, problem.camera_index, problem.point_index)
    grads = {}
    for mode in ("implicit", "gauss_newton"):
        obs = problem.observations.clone().requires_grad_(True)
        result = bundle_adjust(*args, obs, fixed_cameras=[0, 1], backward=mode, **BA_TIGHT)
        assert result.gradient_exact == (mode == "implicit")
        result.points.sum().backward()
        grads[mode] = obs.grad
    assert float((grads["implicit"] - grads["gauss_newton"]).norm() / grads["implicit"].norm()) > 1e-4
    obs = problem.observations.clone().requires_grad_(True)
    with pytest.raises(NotImplementedError, match="backward='unroll'"):
        bundle_adjust(*args, obs, fixed_cameras=[0], backward="unroll")
    result = bundle_adjust(*args, obs, fixed_cameras=[0], backward="none")
    assert not result.points.requires_grad and result.converged and result.gradient_exact is None
    assert not bundle_adjust(*args, obs, fixed_cameras=[0], options=SolverOptions(backward="none")).points.requires_grad


def test_options_object_and_overrides():
    start, data = pose_data()
    base = _pose_solve(start, data, "trivial", options=SolverOptions(max_iterations=2))
    override = _pose_solve(start, data, "trivial", options=SolverOptions(max_iterations=50), max_iterations=2)
    assert torch.equal(base.x, override.x) and (base.iterations <= 2).all()
    with pytest.raises(TypeError, match="'options' must be a SolverOptions"):
        _pose_solve(start, data, "trivial", options={"max_iterations": 2})
    with pytest.raises(ValueError, match="'backward' must be one of"):
        _pose_solve(start, data, "trivial", backward="adjoint")
    with pytest.raises(TypeError, match="unexpected keyword argument"):
        _pose_solve(start, data, "trivial", eta=0.5)  # a bundle-adjustment-only option
    with pytest.raises(ValueError, match="'loss_scale' as a tensor must be 0-dim"):
        _pose_solve(start, {**data, "loss_scale": torch.ones(3, dtype=F64)}, "huber")
    with pytest.raises(ValueError, match="positive finite"):
        _pose_solve(start, {**data, "loss_scale": float("inf")}, "cauchy")


def test_the_cpp_solver_s_codes_are_lm_s():
    """csrc/lm_status.h keeps Status's codes, csrc/refine_kernels.cpp the options' order: checked against lm/."""
    csrc = Path(__file__).parents[1] / "csrc"
    source = (csrc / "refine_kernels.cpp").read_text()
    assert '#include "lm_status.h"' in source
    enum = (csrc / "lm_status.h").read_text()
    enum = enum[enum.index("// torch_imgeom.lm.Status") :]
    enum = enum[: enum.index("};")]
    codes = dict(re.findall(r"(\w+) = (\d+),", enum))
    assert codes == {status.name: str(int(status)) for status in Status}, "csrc/lm_status.h differs from Status"
    struct = source[source.index("struct Options {") :]
    struct = struct[: struct.index("};")]
    fields = re.findall(r"(\w+)[,;]", struct)
    aliases = {
        "initial_radius": "initial_trust_region_radius",
        "max_radius": "max_trust_region_radius",
        "min_radius": "min_trust_region_radius",
    }
    assert [aliases.get(f, f) for f in fields] == list(_CPP_OPTIONS)
    assert set(_CPP_OPTIONS) <= set(SolverOptions.names())
    assert "0 (trivial), 1 (huber) or 2 (cauchy)" in source and _LOSS_CODES == {"trivial": 0, "huber": 1, "cauchy": 2}


def test_masked_nan_correspondences_give_finite_homography_gradients():
    start, data = homography_data(N=12)
    x1, x2 = data["x1"].clone(), data["x2"].clone()
    mask = torch.ones(3, 12, dtype=torch.bool)
    mask[:, -2:] = False
    x1[:, -2:] = torch.nan
    x2[:, -1] = torch.inf
    x1, x2 = x1.requires_grad_(True), x2.requires_grad_(True)
    result = refine_homography(start, x1, x2, mask=mask, loss="cauchy", loss_scale=SCALE, **TIGHT)
    result.H.square().sum().backward()
    assert result.gradient_exact.all()
    for grad in (x1.grad, x2.grad):
        assert torch.isfinite(grad).all() and torch.equal(grad[:, -2:], torch.zeros_like(grad[:, -2:]))
        assert grad[:, :-2].abs().amax() > 0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("loss", LOSSES)
def test_refine_pose_closed_form_hessian_is_autograd_s_at_the_solution(loss, backend):
    """The pose's closed-form cost, gradient and Hessian (left perturbation, then J_l; torch ops
    or the C++ lanes) against double backward, with weights and dropped nan points (by weight and
    a nan X); it leaves out a term of the size of g, so at a solution. Also on a subset of the
    cameras (the backward's index)."""
    start, data = pose_data()
    keep, x, X = data["weights"].clone(), data["x"].clone(), data["X"].clone()
    keep[1, :3] = 0.0
    x[1, :3] = torch.nan
    keep[2, 5] = 0.0
    X[2, 5] = torch.nan
    model = CostModel(_pose_residuals(X, x, keep), _rows_of_points(keep), Loss(loss, SCALE), None, 2, ())
    with torch.no_grad():
        solution = refine_pose(start[:, :3], start[:, 3:], X, x, weights=keep, loss=loss, loss_scale=SCALE, **TIGHT).x
    solution = polish(model, solution)
    for index in (torch.arange(start.shape[0]), torch.tensor([2, 0])):
        cost_auto, g_auto, H_auto = gradient_and_hessian("test", model, solution[index], index)
        cost, g, H = _pose_hessian(X, x, keep, Loss(loss, SCALE), None, backend == "cpp")(solution[index], index)
        assert torch.allclose(cost, cost_auto, rtol=1e-13, atol=0)
        assert torch.allclose(g, g_auto, rtol=0, atol=1e-14)
        assert torch.allclose(H, H_auto, rtol=1e-12, atol=1e-12 * float(H_auto.abs().max()))


@pytest.mark.parametrize("loss", ["trivial", "huber"])
def test_bundle_adjust_covariance_is_the_dense_inverse(ba_problem, loss):
    problem = ba_problem
    result = bundle_adjust(
        problem.cameras,
        problem.points,
        problem.camera_index,
        problem.point_index,
        problem.observations,
        fixed_cameras=[0, 1],
        loss=loss,
        loss_scale=2.0,
        **BA_TIGHT,
    )
    camera_cov, point_cov = result.covariance(cameras=[3, 2], points=[0, 5, 7])
    # Dense: J~ of every free parameter (cameras 2, 3: 9 each; all points), rows scaled by sqrt(rho').
    C, N = problem.cameras.shape[0], problem.points.shape[0]
    free = torch.tensor([2, 3])
    slot = torch.full((C,), -1)
    slot[free] = torch.arange(2)
    variables = Variables(free, torch.arange(N), 9, slot, torch.arange(N))
    xc, xp = variables.extract(result.cameras, result.points)

    def residuals(z):
        cams, pts = variables.assemble(z[:18].reshape(2, 9), z[18:].reshape(N, 3), problem.cameras, problem.points)
        return BALCamera().project(cams[problem.camera_index], pts[problem.point_index]) - problem.observations

    z = torch.cat([xc.flatten(), xp.flatten()])
    J = torch.func.jacrev(residuals)(z)  # (O, 2, P)
    r = residuals(z)
    s = (r * r).sum(-1)
    root = Loss(loss, 2.0).rho(s)[1].sqrt()
    J = (J * root[:, None, None]).flatten(0, 1)
    H = J.T @ J
    dense = torch.linalg.inv(H)
    # Normwise, as rounding allows: two exact methods (Schur complement blocks, a dense inverse)
    # may differ by cond(H) eps of the largest entry. cond(H) is 2.5e8 (trivial) and 3.1e8 (huber),
    # so 5e-8 and 7e-8; measured worst 3.6e-9 and 7.5e-9 (camera 2, at 1 thread; 1.7e-9 to 3e-9
    # at 2). A wrong block is off by O(1). (An elementwise rtol of 1e-8 failed at 1 thread: a test
    # run before this one in the same process had set torch's thread count to 1.)
    bound = float(torch.linalg.cond(H)) * torch.finfo(H.dtype).eps * float(dense.abs().max())
    for k, c in enumerate([3, 2]):
        i = 9 * int(slot[c])
        error = float((camera_cov[k] - dense[i : i + 9, i : i + 9]).abs().max())
        assert error <= bound, f"camera {c}: {error:.3e} > {bound:.3e}"
    for k, p in enumerate([0, 5, 7]):
        i = 18 + 3 * p
        error = float((point_cov[k] - dense[i : i + 3, i : i + 3]).abs().max())
        assert error <= bound, f"point {p}: {error:.3e} > {bound:.3e}"
    with pytest.raises(ValueError, match=r"camera \[0\] are fixed or unobserved"):
        result.covariance(cameras=[0])
    gauge = bundle_adjust(
        problem.cameras, problem.points, problem.camera_index, problem.point_index, problem.observations, **BA_TIGHT
    )
    with pytest.raises(ValueError, match="the gauge is not fixed"):
        gauge.covariance()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("loss", LOSSES)
def test_refine_pose_closed_form_pullback_is_autograd_s(loss, backend, monkeypatch):
    """The closed-form backward (_pose_pullback) against the double backward it replaces, for every
    input at once (x, X, weights with a dropped nan point, a tensor scale; the solution and both costs)."""
    start, data = pose_data()
    x, keep = data["x"].clone(), data["weights"].clone()
    x[2, 4] = torch.nan
    keep[2, 4] = 0.0

    def grads():
        live = {
            "X": data["X"].clone().requires_grad_(True),
            "x": x.clone().requires_grad_(True),
            "weights": keep.clone().requires_grad_(True),
            "loss_scale": torch.tensor(SCALE, dtype=F64, requires_grad=True),
        }
        with torch_imgeom.use_backend(backend):
            result = refine_pose(
                start[:, :3],
                start[:, 3:],
                live["X"],
                live["x"],
                weights=live["weights"],
                loss=loss,
                loss_scale=live["loss_scale"],
                **TIGHT,
            )
        v = torch.randn(3, 6, dtype=F64, generator=torch.Generator().manual_seed(9))
        ((result.x * v).sum() + 3.0 * result.final_cost.sum() - 2.0 * result.initial_cost.sum()).backward()
        return {k: t.grad for k, t in live.items()}

    closed = grads()
    monkeypatch.setattr(torch_imgeom.refine.pose, "_pose_pullback", lambda *_args: None)
    reference = grads()
    for name in closed:
        assert torch.isfinite(closed[name]).all(), name
        scale = float(reference[name].abs().max()) + 1e-300
        assert torch.allclose(closed[name], reference[name], rtol=1e-9, atol=1e-11 * scale), name
