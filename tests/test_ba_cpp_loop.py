"""bundle_adjust's whole trust-region loop in C++ (csrc/ba_minimizer.cpp) against its twin, the
Python loop of torch_imgeom/ba/minimizer.py: the same steps, statuses and messages on shipped and
synthetic problems, every loss, float32, fixed blocks and COLMAP models; which solves run it; the
raw op's bad inputs; non-finite candidates through a projection op of the test's own."""

import importlib.util
import math
import pathlib
import re
import threading

import pytest
import torch

import torch_imgeom
from torch_imgeom import bal, cameras
from torch_imgeom.ba import bundle_adjust, bundle_adjust_bal, synthetic_problem
from torch_imgeom.ba import minimizer as ba_minimizer
from torch_imgeom.ba.cameras import BALCamera, ColmapCamera
from torch_imgeom.lm import SolverOptions, Status

pytestmark = pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "examples" / "data"
FIXED = {"fix_intrinsics": True, "fixed_cameras": [0]}


@pytest.fixture(scope="module")
def shipped():
    return {
        name: bal.load_bal(DATA / name)
        for name in ("dubrovnik-3-7-pre.txt", "bal-ladybug-problem-49-7776-pre-shrink-1800.txt")
    }


@pytest.fixture
def loops(monkeypatch):
    """``run(solve)``: the solve by the C++ loop and by the Python loop, checking which ran."""
    calls = []
    original = ba_minimizer.TrustRegionMinimizer.minimize_in_cpp

    def spy(self, cameras, points):
        calls.append(1)
        return original(self, cameras, points)

    monkeypatch.setattr(ba_minimizer.TrustRegionMinimizer, "minimize_in_cpp", spy)

    def run(solve):
        calls.clear()
        cpp = solve()
        assert calls, "the C++ loop did not run"
        monkeypatch.setattr(ba_minimizer, "run_loop_in_cpp", False)
        calls.clear()
        try:
            python = solve()
        finally:
            monkeypatch.setattr(ba_minimizer, "run_loop_in_cpp", True)
        assert not calls
        return cpp, python

    run.calls = calls
    return run


def _assert_same_solve(cpp, python, rtol, every_field=True, step_rtol=None):
    """The same solve to rtol. A gradient (J^T r) and a step cancel terms larger than themselves:
    they are held to rtol of their largest along the solve (``step_rtol`` for the steps of
    conjugate gradients, whose recurrences lose digits with the condition number); a float32
    solve (``every_field`` False) only in its costs, statuses and steps taken, its parameters
    to rtol of their scale."""
    assert (cpp.status, cpp.iterations) == (python.status, python.iterations)
    # the message's number (a cost change, a step) is itself rounding in float32
    assert cpp.message == python.message if every_field else cpp.message.split(":")[0] == python.message.split(":")[0]
    assert len(cpp.history) == len(python.history)
    gradient = max(h.gradient_max_norm for h in python.history)
    step = max(h.step_norm for h in python.history)
    for a, b in zip(cpp.history, python.history, strict=True):
        assert (a.iteration, a.step_is_successful, a.linear_solver_iterations) == (
            b.iteration,
            b.step_is_successful,
            b.linear_solver_iterations,
        )
        # the costs agree to rtol (their sums take other orders); a cost change is a difference
        # of costs, and the relative decrease that change over the model's
        model_change = abs(b.cost_change / b.relative_decrease) if b.relative_decrease else math.inf
        bounds = {
            "cost": rtol * abs(b.cost),
            "cost_change": rtol * abs(b.cost),
            "gradient_max_norm": rtol * gradient,
            "step_norm": (step_rtol or rtol) * step,
            "relative_decrease": rtol * abs(b.cost) / model_change,
        }
        for name, bound in bounds.items():
            if not every_field and name != "cost":
                continue
            x, y = getattr(a, name), getattr(b, name)
            if math.isfinite(y):
                assert x == pytest.approx(y, rel=rtol, abs=bound), name
            else:
                assert x == y, name
        if every_field:
            # the radius grows by a function of the relative decrease: held as the steps are
            assert a.trust_region_radius == pytest.approx(b.trust_region_radius, rel=step_rtol or rtol)
    assert cpp.initial_cost == pytest.approx(python.initial_cost, rel=rtol)  # sums in other orders
    assert cpp.final_cost == pytest.approx(python.final_cost, rel=rtol)
    scale = max(float(python.cameras.abs().max()), float(python.points.abs().max()))
    torch.testing.assert_close(cpp.cameras, python.cameras, rtol=0, atol=rtol * scale)
    torch.testing.assert_close(cpp.points, python.points, rtol=0, atol=rtol * scale)


@pytest.mark.parametrize(
    "name, settings",
    [
        ("dubrovnik-3-7-pre.txt", FIXED),
        ("dubrovnik-3-7-pre.txt", {**FIXED, "solver": "iterative_schur"}),
        ("bal-ladybug-problem-49-7776-pre-shrink-1800.txt", {"solver": "iterative_schur"}),
        ("dubrovnik-3-7-pre.txt", {**FIXED, "loss": "huber", "loss_scale": 1.0}),
        ("bal-ladybug-problem-49-7776-pre-shrink-1800.txt", FIXED),
        ("bal-ladybug-problem-49-7776-pre-shrink-1800.txt", {"loss": "cauchy", "loss_scale": 2.0, "max_iterations": 6}),
    ],
)
def test_the_cpp_loop_takes_the_python_loop_s_steps_on_shipped_problems(shipped, loops, name, settings):
    cpp, python = loops(lambda: bundle_adjust_bal(shipped[name], **settings))
    # conjugate gradients: the two loops' steps part by 1e-14 at the first, 6e-7 at the 7th of
    # shrink-1800 (37 CG iterations before it), while the costs agree to 1e-11
    _assert_same_solve(cpp, python, rtol=1e-9, step_rtol=1e-5 if "solver" in settings else None)


@pytest.mark.parametrize("solver", ["dense_schur", "iterative_schur"])
@pytest.mark.parametrize("loss", ["trivial", "huber", "cauchy"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_cpp_loop_takes_the_python_loop_s_steps_with_fixed_blocks(loops, loss, dtype, solver):
    problem, _ = synthetic_problem(num_cameras=5, num_points=120, noise=0.7, seed=3, dtype=dtype)
    # float32: the sums' other orders move the costs by float32 rounding, and a tolerance test
    # may then stop one loop an iteration before the other: fewer iterations, where neither stops
    settings = dict(
        loss=loss,
        loss_scale=1.5,
        fixed_cameras=[0, 3],
        fixed_points=[1, 7, 50],
        max_iterations=12 if dtype == torch.float64 else 4,
        solver=solver,
    )
    cpp, python = loops(lambda: bundle_adjust_bal(problem, **settings))
    if dtype == torch.float64:
        _assert_same_solve(cpp, python, rtol=1e-9)
    else:  # one ulp of a loss's log1p moves a float32 step by cond(J) ulps
        _assert_same_solve(cpp, python, rtol=1e-4, every_field=False)
    assert python.history[-1].cost < python.history[0].cost


@pytest.mark.parametrize("solver", ["dense_schur", "iterative_schur"])
def test_the_cpp_loop_projects_a_large_problem_block_by_block_as_the_python_loop_at_once(loops, solver):
    # ba_minimizer.cpp projects kProjectionBlock (16384) observations per call: 2 blocks and a
    # part, with a loss whose corrector rescales the Jacobian rows copied out of each block
    problem, _ = synthetic_problem(num_cameras=8, num_points=9000, noise=0.7, seed=4)
    assert 2 * 16384 < problem.num_observations < 3 * 16384
    settings = dict(solver=solver, loss="huber", loss_scale=1.5, max_iterations=3, fixed_points=[5, 6000])
    cpp, python = loops(lambda: bundle_adjust_bal(problem, **FIXED, **settings))
    _assert_same_solve(cpp, python, rtol=1e-9, step_rtol=1e-5 if solver == "iterative_schur" else None)
    assert cpp.history[-1].cost < cpp.history[0].cost


@pytest.mark.parametrize(
    "overrides",
    [
        {"jacobi_scaling": False},
        {"max_iterations": 0},
        {"max_iterations": 1},
        # PCG: one iteration per step, a reset at every one, a tight eta
        {"solver": "iterative_schur", "max_linear_solver_iterations": 1},
        {"solver": "iterative_schur", "residual_reset_period": 1, "eta": 1e-3},
    ],
)
def test_the_cpp_loop_follows_the_options(loops, overrides):
    problem, _ = synthetic_problem(num_cameras=4, num_points=60, seed=5)
    cpp, python = loops(lambda: bundle_adjust_bal(problem, **FIXED, **overrides))
    _assert_same_solve(cpp, python, rtol=1e-9)
    if "max_iterations" in overrides:
        assert cpp.status == Status.MAX_ITERATIONS and cpp.iterations == overrides["max_iterations"] + 1


# one model of each kind: pinhole, fisheye, a custom map, the longest camera row (6 + 16); on a
# problem this small the C++ loop projects by each model's registered functions (ba_projections.h)
@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "OPENCV", "OPENCV_FISHEYE", "EUCM", "RAD_TAN_THIN_PRISM_FISHEYE"])
def test_the_cpp_loop_runs_colmap_models_as_the_python_loop(loops, model):
    problem, _ = synthetic_problem(num_cameras=4, num_points=80, seed=11)
    camera = ColmapCamera(model)
    spec = cameras.model(model)
    params = spec.default_params(500.0, 640, 480).to(torch.float64)
    poses = problem.cameras[:, :6].clone()
    poses[:, 3:5] = 0.0
    poses[:, 5] = 6.0  # in front of the cameras (COLMAP's cameras look down +z)
    truth = torch.cat([poses, params.expand(poses.shape[0], -1)], dim=-1)
    points = problem.points * 0.3
    g = torch.Generator().manual_seed(0)
    observed = camera.project(truth[problem.camera_index], points[problem.point_index])
    observed = observed + 0.5 * torch.randn(observed.shape, generator=g, dtype=torch.float64)
    start = truth.clone()
    start[:, :6] += 1e-3 * torch.randn(start[:, :6].shape, generator=g, dtype=torch.float64)

    def solve():
        return bundle_adjust(
            start, points, problem.camera_index, problem.point_index, observed, camera_model=camera, **FIXED
        )

    cpp, python = loops(solve)
    _assert_same_solve(cpp, python, rtol=1e-9)
    assert cpp.converged


def test_which_solves_run_in_cpp(loops):
    problem, _ = synthetic_problem(num_cameras=3, num_points=30, seed=2)
    args = (problem.cameras, problem.points, problem.camera_index, problem.point_index, problem.observations)
    ran = loops.calls

    def runs_in_cpp(**settings):
        ran.clear()
        bundle_adjust(*args, **settings)
        return bool(ran)

    assert runs_in_cpp()
    assert runs_in_cpp(fix_intrinsics=True, fixed_cameras=[0])
    assert runs_in_cpp(solver="iterative_schur")
    if importlib.util.find_spec("cholespy") is not None:
        assert not runs_in_cpp(solver="sparse_schur")  # CHOLMOD through Python
    assert not runs_in_cpp(callback=lambda _summary: None)  # it sees every iteration as it happens
    assert not runs_in_cpp(shared_intrinsics=torch.arange(3))  # shared unknowns
    with torch_imgeom.use_backend("torch"):
        assert not runs_in_cpp()
    normalized = (problem.cameras[:, :6], problem.points, problem.camera_index, problem.point_index)
    observed = torch_imgeom.project_points_normalized(
        normalized[0][problem.camera_index, :3],
        normalized[0][problem.camera_index, 3:],
        problem.points[problem.point_index],
    )
    ran.clear()
    bundle_adjust(*normalized, observed, camera_model="normalized", fixed_cameras=[0])
    assert not ran  # its op takes omega and t apart


def test_a_callback_sees_what_the_cpp_loop_reports(loops):
    """The history the C++ loop returns is the one a callback sees in the Python loop."""
    problem, _ = synthetic_problem(num_cameras=4, num_points=60, seed=4)
    seen = []
    with_callback = bundle_adjust_bal(problem, **FIXED, callback=seen.append)
    loops.calls.clear()
    without = bundle_adjust_bal(problem, **FIXED)
    assert loops.calls
    assert seen == with_callback.history and with_callback.final_cost == pytest.approx(without.final_cost, rel=1e-12)
    assert [h.iteration for h in seen] == [h.iteration for h in without.history]
    assert [h.cost for h in seen] == pytest.approx([h.cost for h in without.history], rel=1e-12)
    assert all(b.time >= a.time >= 0 for a, b in zip(without.history, without.history[1:], strict=False))


# --- non-finite candidates, through a projection op of this test's own ---------------------------------

_LIBRARY = torch.library.Library("imgeom_test_loop", "DEF")
_LIBRARY.define("poisoned(Tensor camera, Tensor X) -> Tensor")
_LIBRARY.define("poisoned_jacobians(Tensor camera, Tensor X) -> (Tensor, Tensor, Tensor)")
_POISON = {"calls": 0, "which": lambda _call: False}


def _poisoned(camera, X):
    _POISON["calls"] += 1
    x = torch.ops.torch_imgeom.project_points_bal(camera, X)
    return torch.full_like(x, math.inf) if _POISON["which"](_POISON["calls"]) else x


def _poisoned_jacobians(camera, X):
    return tuple(torch.ops.torch_imgeom.project_points_bal_jacobians(camera, X))


_LIBRARY.impl("poisoned", _poisoned, "CPU")
_LIBRARY.impl("poisoned_jacobians", _poisoned_jacobians, "CPU")
# a projection whose value has the wrong shape (its Jacobians are right), and one of another dtype
_LIBRARY.define("flat(Tensor camera, Tensor X) -> Tensor")
_LIBRARY.define("flat_jacobians(Tensor camera, Tensor X) -> (Tensor, Tensor, Tensor)")
_LIBRARY.impl("flat", lambda camera, X: _poisoned(camera, X)[:, 0].contiguous(), "CPU")
_LIBRARY.impl("flat_jacobians", _poisoned_jacobians, "CPU")
_LIBRARY.define("single(Tensor camera, Tensor X) -> Tensor")
_LIBRARY.define("single_jacobians(Tensor camera, Tensor X) -> (Tensor, Tensor, Tensor)")
_LIBRARY.impl("single", lambda camera, X: _poisoned(camera, X).float(), "CPU")
_LIBRARY.impl("single_jacobians", lambda camera, X: tuple(t.float() for t in _poisoned_jacobians(camera, X)), "CPU")


class _PoisonedBAL(BALCamera):
    """The BAL camera, its cost's projections (call 1: the start's) infinite where chosen."""

    cpp_projection = "imgeom_test_loop::poisoned"

    def project(self, cameras, points):
        return _poisoned(cameras, points)


def _solve_poisoned(which):
    problem, _ = synthetic_problem(num_cameras=4, num_points=50, noise=0.5, seed=8)
    _POISON.update(calls=0, which=which)
    args = (problem.cameras, problem.points, problem.camera_index, problem.point_index, problem.observations)
    return problem, bundle_adjust(*args, camera_model=_PoisonedBAL(), **FIXED)


def test_non_finite_candidates_are_rejected_in_both_loops(loops):
    (_, cpp), (_, python) = loops(lambda: _solve_poisoned(lambda call: call in (2, 3)))
    for result in (cpp, python):
        assert [h.step_is_successful for h in result.history[:4]] == [True, False, False, True]
        assert not math.isfinite(result.history[1].cost) and not math.isfinite(result.history[2].cost)
        assert result.converged and math.isfinite(result.final_cost)
    _assert_same_solve(cpp, python, rtol=1e-9)


def test_non_finite_cost_at_every_trial_step_is_a_numerical_failure_in_both_loops(loops):
    (problem, cpp), (_, python) = loops(lambda: _solve_poisoned(lambda call: call > 1))
    for result in (cpp, python):
        assert result.status == Status.NUMERICAL_FAILURE and not result.converged
        assert "non-finite candidates" in result.message
        assert torch.equal(result.cameras, problem.cameras) and torch.equal(result.points, problem.points)
    _assert_same_solve(cpp, python, rtol=1e-9)


def test_a_start_that_is_not_finite_stops_both_loops(loops):
    (_, cpp), (_, python) = loops(lambda: _solve_poisoned(lambda _call: True))
    for result in (cpp, python):
        assert result.status == Status.NUMERICAL_FAILURE and math.isinf(result.initial_cost)
    # the start's Jacobian (the jacobians op) is finite: the cost is what failed here
    assert cpp.message == python.message


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_raw_op_passes_opcheck(dtype):
    arguments = _raw_arguments()
    for name in ("cameras", "points", "observations"):
        arguments[name] = arguments[name].to(dtype)
    op = torch.ops.torch_imgeom.ba_minimize.default
    # test_aot_dispatch_dynamic compares two runs' outputs bit for bit, and the history's last
    # column is wall time: everything else of two runs is equal
    torch.library.opcheck(
        op, tuple(arguments.values()), test_utils=("test_schema", "test_autograd_registration", "test_faketensor")
    )
    (c1, p1, h1, s1), (c2, p2, h2, s2) = op(*arguments.values()), op(*arguments.values())
    assert torch.equal(c1, c2) and torch.equal(p1, p2) and torch.equal(s1, s2) and torch.equal(h1[:, :9], h2[:, :9])


def test_a_nan_observation_stops_the_raw_op_at_the_start():
    """bundle_adjust refuses non-finite observations; the raw op stops at iteration zero."""
    arguments = _raw_arguments()
    observations = arguments["observations"].clone()
    observations[4, 1] = math.nan
    cameras, points, history, summary = _raw(observations=observations)
    assert Status(int(summary[2])) == Status.NUMERICAL_FAILURE
    assert ba_minimizer.Reason(int(summary[3])) == ba_minimizer.Reason.START_NOT_FINITE
    assert history.shape == (0, 10) and math.isinf(summary[0].item())
    assert torch.equal(cameras, arguments["cameras"]) and torch.equal(points, arguments["points"])


def test_solves_on_several_threads_give_the_bits_of_one_at_a_time():
    problems = [synthetic_problem(num_cameras=4, num_points=80, seed=s)[0] for s in range(3)]
    alone = [bundle_adjust_bal(p, **FIXED) for p in problems]
    results = [None] * 3

    def solve(i):
        results[i] = bundle_adjust_bal(problems[i], **FIXED)

    threads = [threading.Thread(target=solve, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, b in zip(alone, results, strict=True):
        assert torch.equal(a.cameras, b.cameras) and torch.equal(a.points, b.points)
        assert a.iterations == b.iterations and a.final_cost == b.final_cost


# --- the raw op -------------------------------------------------------------------------------------


def _raw_arguments():
    problem, _ = synthetic_problem(num_cameras=3, num_points=20, seed=1)
    num_observations = problem.observations.shape[0]
    order = torch.argsort(problem.point_index, stable=True)
    offsets = torch.zeros(21, dtype=torch.int64)
    offsets[1:] = torch.cumsum(torch.bincount(problem.point_index, minlength=20), 0)
    options = [float(getattr(SolverOptions(), name)) for name in ba_minimizer._CPP_OPTIONS]
    return dict(
        cameras=problem.cameras,
        points=problem.points,
        camera_index=problem.camera_index,
        point_index=problem.point_index,
        observations=problem.observations,
        obs_camera=problem.camera_index.clone(),
        point_order=order,
        point_offsets=offsets,
        active=torch.ones(num_observations, dtype=torch.bool),
        free_cameras=torch.arange(3),
        free_points=torch.arange(20),
        tangent=9,
        projection="torch_imgeom::project_points_bal",
        solver="dense_schur",
        loss=0,
        loss_scale=1.0,
        options=options,
    )


def _raw(**changes):
    arguments = {**_raw_arguments(), **changes}
    return torch.ops.torch_imgeom.ba_minimize(*arguments.values())


def test_the_raw_op_solves_what_bundle_adjust_solves():
    cameras, points, history, summary = _raw()
    arguments = _raw_arguments()
    result = bundle_adjust(
        *(arguments[k] for k in ("cameras", "points", "camera_index", "point_index", "observations"))
    )
    assert torch.equal(cameras, result.cameras) and torch.equal(points, result.points)
    assert history.shape == (result.iterations, 10) and summary[1].item() == result.final_cost
    assert Status(int(summary[2])) == result.status


@pytest.mark.parametrize(
    "changes, error, match",
    [
        (
            {"cameras": torch.zeros(3, 9, 1, dtype=torch.float64)},
            ValueError,
            r"'cameras' must have shape \(C, P\), got \(3, 9, 1\)",
        ),
        ({"points": torch.zeros(20, 2, dtype=torch.float64)}, ValueError, r"'points' must have shape \(N, 3\)"),
        ({"points": torch.zeros(20, 3)}, TypeError, "must be of the cameras' dtype"),
        ({"cameras": torch.zeros(3, 9, dtype=torch.int64)}, TypeError, "'cameras' must be float32 or float64"),
        ({"camera_index": torch.full((2,), 0)}, ValueError, r"'camera_index' must have shape \(\d+,\)"),
        ({"point_order": torch.tensor([10**6])}, ValueError, r"'point_order'\[0\] is 1000000"),
        ({"obs_camera": None}, ValueError, r"'obs_camera'\[0\] is 3, expected -1..2"),
        ({"free_cameras": torch.tensor([0, 5])}, ValueError, r"'free_cameras'\[1\] is 5, expected 0..2"),
        ({"camera_index": None}, TypeError, "'camera_index' must be int64"),
        ({"active": None}, TypeError, "'active' must be bool"),
        ({"tangent": 10}, ValueError, "'tangent' must be in 1..9, got 10"),
        ({"projection": "torch_imgeom::no_such_op"}, ValueError, "'projection' must name an op"),
        ({"projection": "torch_imgeom::project_points_normalized"}, RuntimeError, "schema|Tried to access"),
        ({"projection": "imgeom_test_loop::flat"}, ValueError, r"the projection returned \[\d+\], expected \(\d+, 2\)"),
        (
            {"projection": "imgeom_test_loop::single"},
            TypeError,
            "the projection returned Float, expected the cameras' Double",
        ),
        ({"loss": 7}, ValueError, "'loss' must be 0 .trivial., 1 .huber. or 2 .cauchy., got 7"),
        ({"loss": 1, "loss_scale": -1.0}, ValueError, "'loss_scale' must be positive and finite"),
        ({"options": [1.0, 2.0]}, ValueError, "'options' must have 15 entries, got 2"),
        (
            {"solver": "sparse_schur"},
            ValueError,
            "'solver' must be 'dense_schur' or 'iterative_schur', got 'sparse_schur'",
        ),
    ],
)
def test_the_raw_op_names_what_is_wrong(changes, error, match):
    arguments = _raw_arguments()
    fixes = {
        "obs_camera": lambda: torch.full_like(arguments["obs_camera"], 3),
        "camera_index": lambda: arguments["camera_index"].to(torch.int32),
        "active": lambda: torch.ones_like(arguments["active"], dtype=torch.uint8),
    }
    changes = {k: (fixes[k]() if v is None else v) for k, v in changes.items()}
    with pytest.raises(error, match=match):
        _raw(**changes)


def test_the_cpp_sources_keep_the_python_codes():
    """csrc/ba_minimizer.cpp keeps Reason's codes (Status's: csrc/lm_status.h, tested with
    refine's) and the options' order."""
    source = (ROOT / "csrc" / "ba_minimizer.cpp").read_text()
    assert '#include "lm_status.h"' in source
    block = source[source.index("// torch_imgeom.ba.minimizer.Reason") :]
    codes = dict(re.findall(r"(\w+) = (\d+),", block[: block.index("};")]))
    assert codes == {reason.name: str(int(reason)) for reason in ba_minimizer.Reason}
    struct = source[source.index("struct Options {") :]
    fields = re.findall(r"(\w+)[,;]", struct[: struct.index("};")])
    aliases = {
        "initial_radius": "initial_trust_region_radius",
        "max_radius": "max_trust_region_radius",
        "min_radius": "min_trust_region_radius",
    }
    assert [aliases.get(f, f) for f in fields] == list(ba_minimizer._CPP_OPTIONS)
    assert set(ba_minimizer._CPP_OPTIONS) <= set(SolverOptions.names())


def test_strided_inputs_give_the_bits_of_contiguous_ones(loops):
    """Views that are not contiguous (every other row, a transpose) reach the C++ loop as they are."""
    problem, _ = synthetic_problem(num_cameras=4, num_points=60, seed=9)
    contiguous = (problem.cameras, problem.points, problem.camera_index, problem.point_index, problem.observations)
    strided = (
        torch.stack([problem.cameras, problem.cameras], 1)[:, 0],
        problem.points.T.contiguous().T,
        torch.stack([problem.camera_index, problem.point_index], 1)[:, 0],
        torch.stack([problem.point_index, problem.camera_index], 1)[:, 0],
        problem.observations.T.contiguous().T,
    )
    assert not any(t.is_contiguous() for t in strided)
    loops.calls.clear()
    a, b = bundle_adjust(*contiguous, **FIXED), bundle_adjust(*strided, **FIXED)
    assert len(loops.calls) == 2
    assert torch.equal(a.cameras, b.cameras) and torch.equal(a.points, b.points) and a.final_cost == b.final_cost


# --- the setup in C++: the structure and the behind-camera count ---------------------------------


def _structure_cases():
    """(C, N, camera_index, point_index, camera_fixed, point_fixed, seen_cameras): random problems with
    fixed, unseen and once-seen blocks, every observation fixed, none at all, and a rank's override."""
    g = torch.Generator().manual_seed(3)
    cases = []
    for C, N, num_obs, seen in (
        (4, 9, 40, False),
        (7, 30, 25, False),
        (3, 5, 0, False),
        (6, 12, 30, True),
        (1, 1, 3, False),
    ):
        ci, pi = torch.randint(0, C, (num_obs,), generator=g), torch.randint(0, N, (num_obs,), generator=g)
        for fix_c, fix_p in ((0.0, 0.0), (0.4, 0.3), (1.0, 1.0), (0.0, 1.0)):
            camera_fixed = torch.rand(C, generator=g) < fix_c
            point_fixed = torch.rand(N, generator=g) < fix_p
            seen_cameras = torch.rand(C, generator=g) < 0.7 if seen else None
            cases.append((C, N, ci, pi, camera_fixed, point_fixed, seen_cameras))
    C, N, ci, pi, camera_fixed, point_fixed, _ = cases[5]  # strided: every other entry of longer tensors
    twice = torch.stack([ci, torch.zeros_like(ci)], -1).flatten()[::2], torch.stack([pi, pi], -1).flatten()[::2]
    masks = tuple(torch.stack([m, ~m], -1).flatten()[::2] for m in (camera_fixed, point_fixed))
    assert not twice[0].is_contiguous() and torch.equal(twice[0], ci) and torch.equal(masks[1], point_fixed)
    cases.append((C, N, *twice, *masks, None))
    return cases


def test_the_structure_op_builds_the_torch_twin_s_structure():
    """ba_structure (one pass in C++) gives build_structure's torch twin's tensors and counts exactly:
    the numbering, each point's observations in observation order, the derived counts."""
    from torch_imgeom.ba import problem

    for C, N, ci, pi, camera_fixed, point_fixed, seen in _structure_cases():
        args = (C, N, ci, pi, camera_fixed, point_fixed, 9, seen)
        cpp, twin = problem.build_structure(*args, kernel=True), problem.build_structure(*args, kernel=False)
        for name in problem.Structure.__dataclass_fields__:
            if name == "cache":
                continue
            a, b = getattr(cpp, name), getattr(twin, name)
            if isinstance(b, torch.Tensor):
                assert a.dtype == b.dtype and torch.equal(a, b), name
            else:
                assert a == b, name
        assert cpp.num_residuals == twin.num_residuals and cpp.num_free_cameras == twin.num_free_cameras


@pytest.mark.parametrize(
    "changes, error, match",
    [
        (
            {"camera_index": torch.tensor([0, 5])},
            ValueError,
            r"ba_structure: argument 'camera_index'\[1\] is 5, expected 0..2",
        ),
        (
            {"point_index": torch.tensor([0, -1])},
            ValueError,
            r"ba_structure: argument 'point_index'\[1\] is -1, expected 0..3",
        ),
        (
            {"point_index": torch.tensor([0, 1, 2])},
            ValueError,
            r"'point_index' must have shape \(2,\) like 'camera_index', got \(3,\)",
        ),
        ({"camera_index": torch.tensor([0, 1], dtype=torch.int32)}, TypeError, "'camera_index' must be int64, got Int"),
        ({"camera_fixed": torch.zeros(3)}, TypeError, "'camera_fixed' must be bool, got Float"),
        (
            {"point_fixed": torch.zeros(2, 2, dtype=torch.bool)},
            ValueError,
            r"'point_fixed' must have shape \(n,\), got \(2, 2\)",
        ),
        (
            {"seen_cameras": torch.ones(2, dtype=torch.bool)},
            ValueError,
            r"'seen_cameras' must have shape \(3,\) like 'camera_fixed'",
        ),
    ],
)
def test_the_structure_op_names_what_is_wrong(changes, error, match):
    arguments = {
        "camera_index": torch.tensor([0, 1]),
        "point_index": torch.tensor([0, 3]),
        "camera_fixed": torch.zeros(3, dtype=torch.bool),
        "point_fixed": torch.zeros(4, dtype=torch.bool),
        "seen_cameras": None,
    }
    torch.ops.torch_imgeom.ba_structure(*arguments.values())  # the good call runs
    with pytest.raises(error, match=match):
        torch.ops.torch_imgeom.ba_structure(*{**arguments, **changes}.values())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_setup_ops_pass_opcheck(dtype):
    C, N, ci, pi, camera_fixed, point_fixed, seen = _structure_cases()[5]
    torch.library.opcheck(torch.ops.torch_imgeom.ba_structure.default, (ci, pi, camera_fixed, point_fixed, seen))
    g = torch.Generator().manual_seed(4)
    cameras, points = torch.randn(C, 9, generator=g, dtype=dtype), torch.randn(N, 3, generator=g, dtype=dtype)
    torch.library.opcheck(torch.ops.torch_imgeom.ba_count_behind.default, (cameras, points, ci, pi, -1.0))
    observations = torch.randn(ci.numel(), 2, generator=g, dtype=dtype)
    torch.library.opcheck(torch.ops.torch_imgeom.ba_find_bad_inputs.default, (cameras, points, observations, ci, pi))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("model", [BALCamera(), ColmapCamera("OPENCV"), torch_imgeom.ba.cameras.NormalizedCamera()])
def test_the_behind_count_op_counts_the_model_s_depths(model, dtype):
    """ba_count_behind counts where the model's own depth (its torch formula) is <= 0: about half
    of the observations here, with rotations up to pi, a zero one and points at depth 0."""
    from torch_imgeom.ba.adjust import _behind

    g = torch.Generator().manual_seed(5)
    C, N, num_obs = 6, 40, 300
    cameras = torch.randn(C, model.num_params, generator=g, dtype=torch.float64)
    cameras[:, :3] *= (
        3.0 / cameras[:, :3].norm(dim=-1, keepdim=True) * torch.rand(C, 1, generator=g, dtype=torch.float64)
    )
    cameras[0, :6] = 0.0  # no rotation: the depth is the point's z
    points = torch.randn(N, 3, generator=g, dtype=torch.float64)
    points[:4, 2] = 0.0  # on camera 0's plane: depth 0 counts as behind
    points[4] = math.nan  # a nan depth is not <= 0: not counted by either
    cameras, points = cameras.to(dtype), points.to(dtype)
    ci, pi = torch.randint(0, C, (num_obs,), generator=g), torch.randint(0, N, (num_obs,), generator=g)
    ci[:5], pi[:5] = 0, torch.arange(5)
    expected = int((model.depth(cameras[ci], points[pi]) <= 0).sum())
    assert 0.3 * num_obs < expected < 0.7 * num_obs
    assert int(torch.ops.torch_imgeom.ba_count_behind(cameras, points, ci, pi, model.depth_sign)) == expected
    assert _behind(model, cameras, points, ci, pi, kernel=True) == expected


def test_the_behind_count_op_names_what_is_wrong():
    cameras, points, index = (
        torch.zeros(2, 9, dtype=torch.float64),
        torch.zeros(3, 3, dtype=torch.float64),
        torch.tensor([0, 1]),
    )
    count = torch.ops.torch_imgeom.ba_count_behind
    assert int(count(cameras, points, index, index, 1.0)) == 2  # depth 0: behind
    for args, error, match in (
        (
            (cameras.float(), points, index, index, 1.0),
            TypeError,
            "'points' must be of the cameras' dtype Float, got Double",
        ),
        ((cameras.int(), points, index, index, 1.0), TypeError, "'cameras' must be float32 or float64, got Int"),
        (
            (cameras[:, :5], points, index, index, 1.0),
            ValueError,
            r"'cameras' must have shape \(C, P\) with P >= 6, got \(2, 5\)",
        ),
        ((cameras, points[:, :2], index, index, 1.0), ValueError, r"'points' must have shape \(N, 3\), got \(3, 2\)"),
        ((cameras, points, index + 1, index, 1.0), ValueError, r"'camera_index'\[1\] is 2, expected 0..1"),
        ((cameras, points, index, index[:1], 1.0), ValueError, r"'point_index' must have shape \(2,\), got \(1,\)"),
        ((cameras, points, index, index, 0.5), ValueError, "'sign' must be 1 or -1, got 0.5"),
    ):
        with pytest.raises(error, match=match):
            count(*args)


def _bad_input_cases():
    """(cameras, points, observations, camera_index, point_index) with non-finite rows and indices
    out of range in various places, float32 and float64, strided, empty."""
    g = torch.Generator().manual_seed(6)
    cases = []
    for dtype in (torch.float64, torch.float32):
        C, N, num_obs = 4, 7, 25
        good = (
            torch.randn(C, 9, generator=g, dtype=dtype),
            torch.randn(N, 3, generator=g, dtype=dtype),
            torch.randn(num_obs, 2, generator=g, dtype=dtype),
            torch.randint(0, C, (num_obs,), generator=g),
            torch.randint(0, N, (num_obs,), generator=g),
        )
        cases.append(good)
        for k, row, col, value in (
            (0, 2, 8, math.nan),
            (1, 6, 0, math.inf),
            (2, 24, 1, -math.inf),
            (2, 0, 0, math.nan),
        ):
            bad = [t.clone() for t in good]
            bad[k][row, col] = value
            bad[k][row - 1, 0] = math.nan  # a second row: the count
            cases.append(tuple(bad))
        for k, position, value in ((3, 0, C), (3, 24, -1), (4, 11, N), (4, 12, -5)):
            bad = [t.clone() for t in good]
            bad[k][position] = value
            bad[k][position + 1 if position < 24 else 0] = value  # the first is named
            cases.append(tuple(bad))
        strided = (
            good[0].t().contiguous().t(),
            good[1][::1],
            torch.randn(num_obs, 4, generator=g, dtype=dtype)[:, ::2],
        )
        cases.append((*strided, good[3].repeat(2)[::2], good[4]))
    empty = torch.empty(0, 2, dtype=torch.float64), torch.empty(0, dtype=torch.int64)
    cases.append(
        (torch.zeros(1, 9, dtype=torch.float64), torch.zeros(0, 3, dtype=torch.float64), *empty[:1], *empty[1:] * 2)
    )
    return cases


@pytest.mark.parametrize("case", range(len(_bad_input_cases())))
def test_the_input_check_op_finds_what_its_torch_twin_finds(case):
    from torch_imgeom.ba.adjust import _first_not_finite, _first_out_of_range

    cameras, points, observations, ci, pi = _bad_input_cases()[case]
    found = torch.ops.torch_imgeom.ba_find_bad_inputs(cameras, points, observations, ci, pi).tolist()
    expected = [_first_out_of_range(ci, cameras.shape[0]), _first_out_of_range(pi, points.shape[0])]
    for value in (observations, cameras, points):
        expected += _first_not_finite(value)
    assert found == expected


@pytest.mark.parametrize("case", range(len(_bad_input_cases())))
def test_bundle_adjust_names_a_bad_input_alike_on_both_backends(case):
    cameras, points, observations, ci, pi = _bad_input_cases()[case]
    messages = []
    for backend in ("cpp", "torch"):
        with torch_imgeom.use_backend(backend):
            try:
                bundle_adjust(cameras, points, ci, pi, observations, max_iterations=1)
                messages.append(None)
            except ValueError as error:
                messages.append(str(error))
    assert messages[0] == messages[1]
    assert (messages[0] is None) == (case in (0, 9, 10, 19, 20))  # the good, strided and empty problems


def test_the_input_check_op_names_what_is_wrong():
    cameras, points, observations, index = (
        torch.zeros(2, 9, dtype=torch.float64),
        torch.zeros(3, 3, dtype=torch.float64),
        torch.zeros(2, 2, dtype=torch.float64),
        torch.tensor([0, 1]),
    )
    find = torch.ops.torch_imgeom.ba_find_bad_inputs
    assert find(cameras, points, observations, index, index).tolist() == [-1, -1, -1, 0, -1, 0, -1, 0]
    for args, error, match in (
        (
            (cameras.int(), points, observations, index, index),
            TypeError,
            "'cameras' must be float32 or float64, got Int",
        ),
        (
            (cameras, points[0], observations, index, index),
            ValueError,
            r"'points' must have shape \(n, k\), got \(3,\)",
        ),
        ((cameras, points, observations, index.int(), index), TypeError, "'camera_index' must be int64, got Int"),
        (
            (cameras, points, observations, index, index[:1]),
            ValueError,
            r"'point_index' must have shape \(2,\) like 'observations', got \(1,\)",
        ),
    ):
        with pytest.raises(error, match=match):
            find(*args)
