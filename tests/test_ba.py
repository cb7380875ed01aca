"""Bundle adjustment: Ceres's results on the shipped BAL problems (both solvers), its traces, the
torch path, camera models, fixed parameters, robust losses, two gloo ranks, and every bad input."""

from __future__ import annotations

import csv
import math
import os
import pathlib
import subprocess
import sys

import pytest
import torch

import torch_imgeom
from torch_imgeom.ba import NormalizedCamera, bundle_adjust, bundle_adjust_bal, synthetic_problem, write_bal
from torch_imgeom.bal import bal_project, load_bal
from torch_imgeom.lm import Status

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "examples" / "data"
TRACES = ROOT / "benchmarks" / "ba" / "ceres_traces"
LADYBUG = DATA / "problem-49-7776-pre.txt"
SHRINK = DATA / "bal-ladybug-problem-49-7776-pre-shrink-1800.txt"
DUBROVNIK = DATA / "dubrovnik-3-7-pre.txt"
F64 = torch.float64
FIXED = {"fix_intrinsics": True, "fixed_cameras": [0]}


@pytest.fixture(scope="module")
def problems():
    return {path.name: load_bal(path) for path in (LADYBUG, SHRINK, DUBROVNIK)}


# (file, fixed, solver, initial, final, iterations): Ceres 2.2.0 for dense_schur (the table),
# native Ceres 2.1 for iterative_schur with SCHUR_JACOBI (benchmarks/ba/ceres_reference.md).
CERES = [
    (LADYBUG, False, "dense_schur", 8.509124607e05, 1.334431840e04, 32),
    (LADYBUG, True, "dense_schur", 8.509124607e05, 1.636727490e04, 7),
    (SHRINK, False, "dense_schur", 2.345197986e05, 3.001362099e03, 8),
    (SHRINK, True, "dense_schur", 2.345197986e05, 3.581163404e03, 4),
    (LADYBUG, False, "iterative_schur", 8.509124607e05, 1.334431667e04, 33),
    (LADYBUG, True, "iterative_schur", 8.509124607e05, 1.636727787e04, 7),
    (SHRINK, False, "iterative_schur", 2.345197986e05, 3.001359330e03, 9),
    (SHRINK, True, "iterative_schur", 2.345197986e05, 3.581164170e03, 5),
]


@pytest.mark.parametrize(
    ("path", "fixed", "solver", "initial", "final", "iterations"),
    CERES,
    ids=[f"{p.stem[:16]}-{'fixed' if f else 'full'}-{s}" for p, f, s, *_ in CERES],
)
def test_reproduces_ceres(problems, path, fixed, solver, initial, final, iterations):
    result = bundle_adjust_bal(problems[path.name], solver=solver, **(FIXED if fixed else {}))
    assert result.status == Status.FUNCTION_TOLERANCE, result.message
    assert result.initial_cost == pytest.approx(initial, rel=1e-9)
    assert result.final_cost == pytest.approx(final, rel=1e-6)
    assert abs(result.final_cost - final) / final < 1e-9  # in fact to the printed digits
    assert result.iterations == iterations


def _trace(name):
    with open(TRACES / name) as f:
        return {int(row[1]): float(row[2]) for row in csv.reader(f) if row[0] == "iter" and row[1] != "iteration"}


@pytest.mark.parametrize(
    ("trace", "path", "fixed", "solver", "tolerance"),
    [
        ("problem-49-7776-pre-full-dense_schur.csv", LADYBUG, False, "dense_schur", 1e-9),
        ("problem-49-7776-pre-full-iterative_schur.csv", LADYBUG, False, "iterative_schur", 1e-8),
        ("bal-ladybug-problem-49-7776-pre-shrink-1800-fixed-dense_schur.csv", SHRINK, True, "dense_schur", 1e-10),
    ],
    ids=["ladybug-dense", "ladybug-iterative", "shrink-fixed-dense"],
)
def test_every_iteration_follows_ceres_s_trace(problems, trace, path, fixed, solver, tolerance):
    expected = _trace(trace)
    result = bundle_adjust_bal(problems[path.name], solver=solver, **(FIXED if fixed else {}))
    assert [h.iteration for h in result.history] == sorted(expected)
    for h in result.history:
        assert abs(h.cost - expected[h.iteration]) / expected[h.iteration] < tolerance, h


def test_an_underdetermined_problem_is_reported_not_solved(problems):
    p = problems[DUBROVNIK.name]
    result = bundle_adjust_bal(p)
    assert result.status == Status.TOO_FEW_RESIDUALS and result.iterations == 0
    assert (result.num_parameters, result.num_residuals) == (48, 38)
    assert "48 free parameters, 38 residuals" in result.message
    assert torch.equal(result.cameras, p.cameras) and torch.equal(result.points, p.points)
    assert result.final_cost == pytest.approx(2.764219984e03, rel=1e-9)


def test_dubrovnik_with_fixed_intrinsics_and_camera_matches_ceres(problems):
    result = bundle_adjust_bal(problems[DUBROVNIK.name], **FIXED)  # 33 parameters, 38 residuals
    assert result.final_cost == pytest.approx(2.319915272e00, rel=1e-6)
    assert result.iterations == 7


@pytest.mark.parametrize("solver", ["dense_schur", "iterative_schur"])
def test_the_torch_path_reproduces_ceres_too(problems, solver):
    with torch_imgeom.use_backend("torch"):
        result = bundle_adjust_bal(problems[SHRINK.name], solver=solver, **FIXED)
    final = 3.581163404e03 if solver == "dense_schur" else 3.581164170e03
    assert result.final_cost == pytest.approx(final, rel=1e-9)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
@pytest.mark.parametrize("solver", ["dense_schur", "iterative_schur"])
@pytest.mark.parametrize("loss", ["trivial", "huber", "cauchy"])
def test_cpp_and_torch_paths_take_the_same_steps(solver, loss):
    # Two fixed cameras fix the scale gauge too; with one, points may drift along it by
    # round-off and the comparison would measure the gauge, not the solvers.
    problem, _ = synthetic_problem(num_cameras=6, num_points=150, noise=1.0, seed=4)
    runs = {}
    for backend in ("torch", "cpp"):
        with torch_imgeom.use_backend(backend):
            runs[backend] = bundle_adjust_bal(problem, solver=solver, loss=loss, loss_scale=2.0, fixed_cameras=[0, 1])
    a, b = runs["torch"], runs["cpp"]
    assert a.iterations == b.iterations
    for ha, hb in zip(a.history, b.history, strict=True):
        assert ha.cost == pytest.approx(hb.cost, rel=1e-9)
    torch.testing.assert_close(a.points, b.points, rtol=1e-7, atol=1e-7)
    torch.testing.assert_close(a.cameras, b.cameras, rtol=1e-7, atol=1e-7)


# --- what a user checks: the truth comes back -------------------------------------------------


def _anchored(problem, truth):
    """The problem with every camera's intrinsics started at the truth (camera 0 starts there):
    fixed, they leave no focal-length error that no other parameter could absorb. (Free radial
    distortion fitted to outliers is a long, ill-conditioned valley: native Ceres does not
    converge there in 100 iterations either.)"""
    assert torch.equal(problem.cameras[0], truth.cameras[0])
    cameras = problem.cameras.clone()
    cameras[:, 6:] = truth.cameras[:, 6:]
    return type(problem)(cameras, problem.points, problem.camera_index, problem.point_index, problem.observations)


def test_noise_free_problem_converges_to_zero_cost():
    problem, truth = synthetic_problem(num_cameras=8, num_points=300, noise=0.0, seed=1)
    problem = _anchored(problem, truth)
    result = bundle_adjust_bal(problem, **FIXED)
    assert result.converged and result.final_cost < 1e-12 * result.initial_cost
    predicted = bal_project(result.cameras[problem.camera_index], result.points[problem.point_index])
    assert float((predicted - problem.observations).abs().max()) < 1e-6


def test_the_normalized_camera_model_is_one_small_class():
    problem, truth = synthetic_problem(num_cameras=6, num_points=200, noise=0.0, seed=2)
    cameras = truth.cameras[:, :6].clone()
    cameras[1:] += 0.01 * torch.randn(5, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    model = NormalizedCamera()
    observed = model.project(truth.cameras[problem.camera_index, :6], truth.points[problem.point_index])
    points = truth.points + 0.01
    result = bundle_adjust(
        cameras,
        points,
        problem.camera_index,
        problem.point_index,
        observed,
        camera_model="normalized",
        fixed_cameras=[0],
    )
    assert result.converged and result.final_cost < 1e-20


def test_fixed_parameters_do_not_move():
    problem, _ = synthetic_problem(num_cameras=6, num_points=200, noise=0.5, seed=3)
    fixed_points = [0, 5, 17]
    result = bundle_adjust_bal(problem, fix_intrinsics=True, fixed_cameras=[0, 2], fixed_points=fixed_points)
    assert result.converged
    assert torch.equal(result.cameras[[0, 2]], problem.cameras[[0, 2]])
    assert torch.equal(result.cameras[:, 6:], problem.cameras[:, 6:])
    assert torch.equal(result.points[fixed_points], problem.points[fixed_points])
    assert not torch.equal(result.cameras[1], problem.cameras[1])
    mask = torch.zeros(problem.num_points, dtype=torch.bool)
    mask[fixed_points] = True
    again = bundle_adjust_bal(problem, fix_intrinsics=True, fixed_cameras=[0, 2], fixed_points=mask)
    assert again.final_cost == result.final_cost


CERES_ROBUST = {"huber": 4.454062015e04, "cauchy": 1.826154335e03}


def test_robust_losses_resist_outliers():
    problem, truth = synthetic_problem(num_cameras=8, num_points=400, noise=0.5, seed=5)
    problem = _anchored(problem, truth)
    obs = problem.observations.clone()
    bad = torch.arange(0, problem.num_observations, 20)  # 5% outliers, 200 pixels off
    obs[bad] += 200.0
    p = type(problem)(problem.cameras, problem.points, problem.camera_index, problem.point_index, obs)
    good = torch.ones(problem.num_observations, dtype=torch.bool)
    good[bad] = False
    errors = {}
    for loss in ("trivial", "huber", "cauchy"):
        result = bundle_adjust_bal(p, loss=loss, loss_scale=2.0, max_iterations=100, **FIXED)
        # Plain least squares bends the scene toward the outliers down a long valley and does
        # not settle in 100 iterations; the robust losses must, at native Ceres 2.1's cost
        # (benchmarks/ba/ceres_bal on this problem written by write_bal: huber in 64 iterations).
        assert result.converged or loss == "trivial", (loss, result.message)
        if loss in CERES_ROBUST:
            # Huber creeps down the valley by ~1e-6 of the cost per step until function_tolerance
            # (1e-6) stops it, so where it stops moves with the last bits of J (64 iterations in
            # Ceres, 64 or 68 here with two exact J formulas): the cost is pinned to the
            # tolerance the issue asks for, not to the step it happens to stop on.
            assert result.final_cost == pytest.approx(CERES_ROBUST[loss], rel=1e-6)
        predicted = bal_project(result.cameras[p.camera_index], result.points[p.point_index])
        errors[loss] = float((predicted - obs)[good].norm(dim=-1).median())
    assert errors["huber"] < 1.0 and errors["cauchy"] < 1.0  # the noise is 0.5 px
    assert errors["trivial"] > 2 * errors["cauchy"]


def test_threads_change_rounding_only():
    problem, _ = synthetic_problem(num_cameras=10, num_points=2000, noise=0.5, seed=6)
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(bundle_adjust_bal(problem, solver="iterative_schur", **FIXED))
    finally:
        torch.set_num_threads(before)
    assert results[0].iterations == results[1].iterations
    assert results[0].final_cost == pytest.approx(results[1].final_cost, rel=1e-9)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
def test_the_point_kernels_split_skewed_tracks_by_work_and_cover_every_point():
    """The per-point kernels split the points into chunks of equal work (csrc/imgeom_parallel.h's
    Chunks::balanced), not equal counts: with one point of 300 observations among 600 of two, every
    thread count gives 1 thread's results (a point dropped or counted twice would not) and the same
    bits every time."""
    ops = torch.ops.torch_imgeom
    g = torch.Generator().manual_seed(11)
    C, nc = 6, 9
    tracks = [300] + [2] * 600 + [40] * 3
    cam = torch.cat([torch.arange(k) % C for k in tracks])
    cam[5::97] = -1  # some observations of fixed cameras
    offsets = torch.tensor([0, *torch.tensor(tracks).cumsum(0).tolist()])
    num_obs, Nf = int(offsets[-1]), len(tracks)
    order = torch.randperm(num_obs, generator=g)  # observations stored in another order than the points'
    obs_camera = torch.empty_like(cam)
    obs_camera[order] = cam
    Jc, Jp = (torch.randn(num_obs, 2, k, generator=g, dtype=F64) for k in (nc, 3))
    r = torch.randn(num_obs, 2, generator=g, dtype=F64)
    Dc, Dp = torch.rand(C, nc, generator=g, dtype=F64) + 0.5, torch.rand(Nf, 3, generator=g, dtype=F64) + 0.5
    y = torch.randn(C * nc, generator=g, dtype=F64)

    def kernels() -> list[torch.Tensor]:
        S, rhs, blocks, ftf, inv, etr = ops.ba_eliminate(Jc, Jp, r, obs_camera, order, offsets, Dc, Dp, C, True)
        _, rhs_i, blocks_i, *_ = ops.ba_eliminate(Jc, Jp, r, obs_camera, order, offsets, Dc, Dp, C, False)
        points, model = ops.ba_back_substitute(Jc, Jp, r, obs_camera, order, offsets, inv, etr, y)
        matvec = ops.ba_schur_matvec(Jc, Jp, obs_camera, order, offsets, inv, ftf, y)
        return [S, rhs, blocks, inv, etr, rhs_i, blocks_i, points, model, matvec]

    previous = ops._set_kernel_threads(1)
    try:
        one = kernels()
        for threads in (2, 3, 8):
            ops._set_kernel_threads(threads)
            first, again = kernels(), kernels()
            for a, b, ref in zip(first, again, one, strict=True):
                assert torch.equal(a, b), threads
                torch.testing.assert_close(a, ref, rtol=1e-12, atol=1e-12 * float(ref.abs().max()))
    finally:
        ops._set_kernel_threads(previous)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
def test_a_solve_leaves_the_thread_settings_as_it_found_them():
    problem, _ = synthetic_problem(num_cameras=5, num_points=300, noise=0.5, seed=6)
    before = torch.get_num_threads()
    seen = []
    try:
        torch.set_num_threads(2)
        # inside: torch's ops on one thread, the kernels on the two the caller had
        result = bundle_adjust_bal(problem, callback=lambda _it: seen.append(torch.get_num_threads()), **FIXED)
        assert set(seen) == {1} and torch.get_num_threads() == 2
        assert torch.ops.torch_imgeom._set_kernel_threads(0) == 0  # no override left behind

        # and after a failure inside the solve, too
        def fail(_it):
            raise RuntimeError("callback failed")

        with pytest.raises(RuntimeError, match="callback failed"):
            bundle_adjust_bal(problem, callback=fail, **FIXED)
        assert torch.get_num_threads() == 2 and torch.ops.torch_imgeom._set_kernel_threads(0) == 0
    finally:
        torch.set_num_threads(before)
    assert result.converged


def _fresh_thread(f):
    """f() on a new thread (whose first torch op is in f), its result."""
    import threading

    out: list = []
    t = threading.Thread(target=lambda: out.append(f()))
    t.start()
    t.join()
    return out[0]


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
def test_a_solve_changes_only_its_own_thread_s_counts():
    """Inside threads_for_kernels: this thread's torch ops on 1 thread, its kernels on the 2 it
    had; a thread started meanwhile, and every other thread, keep 2; all restored after. Before,
    torch.set_num_threads(1) made every thread started during a solve keep 1."""
    from torch_imgeom._backend import threads_for_kernels

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with threads_for_kernels(True):
            inside = torch.get_num_threads(), torch.ops.torch_imgeom._set_kernel_threads(0)
            torch.ops.torch_imgeom._set_kernel_threads(inside[1])
            started_meanwhile = _fresh_thread(torch.get_num_threads)
            with threads_for_kernels(True):  # nested (a solve inside a solve): its kernels keep 2
                nested = torch.ops.torch_imgeom._set_kernel_threads(0)
                torch.ops.torch_imgeom._set_kernel_threads(nested)
        assert inside == (1, 2) and started_meanwhile == 2 and nested == 2
        assert torch.get_num_threads() == 2 and torch.ops.torch_imgeom._set_kernel_threads(0) == 0
        assert _fresh_thread(torch.get_num_threads) == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
def test_a_thread_born_during_another_s_solve_solves_with_the_same_bits():
    """A thread whose first torch op runs while another thread solves, then solves itself once
    that one is done: the bits of the same solve on this thread. Before, it started at 1 torch
    thread (the other solve's torch.set_num_threads(1)), recorded 1 for its own solve and summed
    over other chunks (about 1 concurrent run in 12 of the several-threads test failed so)."""
    import threading

    from torch_imgeom._backend import threads_for_kernels

    problem, _ = synthetic_problem(num_cameras=4, num_points=80, seed=1)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        alone = bundle_adjust_bal(problem, **FIXED)
        inside, born, done = threading.Event(), threading.Event(), threading.Event()
        out = {}

        def other() -> None:
            with threads_for_kernels(True):
                inside.set()
                born.wait(30)
            done.set()

        def late() -> None:
            inside.wait(30)
            out["threads"] = torch.get_num_threads()  # this thread's first torch call, during the other's solve
            born.set()
            done.wait(30)
            out["result"] = bundle_adjust_bal(problem, **FIXED)

        workers = [threading.Thread(target=f) for f in (other, late)]
        for t in workers:
            t.start()
        for t in workers:
            t.join()
        result = out["result"]
        assert out["threads"] == 2
        assert torch.equal(result.cameras, alone.cameras) and torch.equal(result.points, alone.points)
        assert result.final_cost == alone.final_cost
    finally:
        torch.set_num_threads(before)


def test_solves_on_several_python_threads_at_once_agree_with_one_by_one():
    # The kernels' pool takes one job at a time; a second caller runs its chunks itself.
    import threading

    problems = [synthetic_problem(num_cameras=6, num_points=800, noise=0.5, seed=s)[0] for s in range(3)]
    alone = [bundle_adjust_bal(p, solver="iterative_schur", **FIXED) for p in problems]
    together: dict[int, object] = {}

    def solve(k):
        together[k] = bundle_adjust_bal(problems[k], solver="iterative_schur", **FIXED)

    threads = [threading.Thread(target=solve, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(3):
        assert together[k].iterations == alone[k].iterations
        assert together[k].final_cost == pytest.approx(alone[k].final_cost, rel=1e-9)


# --- structure the solver must tolerate ----------------------------------------------------------


def test_unobserved_blocks_single_views_and_points_behind_are_reported():
    problem, _ = synthetic_problem(num_cameras=5, num_points=100, noise=0.5, seed=7)
    cameras = torch.cat([problem.cameras, problem.cameras[:1]])  # camera 5: no observation
    points = torch.cat([problem.points, torch.zeros(1, 3, dtype=torch.float64)])  # point 100: none
    keep = torch.ones(problem.num_observations, dtype=torch.bool)
    first = (problem.point_index == 3).nonzero().flatten()
    keep[first[1:]] = False  # point 3 seen once
    ci, pi, obs = problem.camera_index[keep], problem.point_index[keep], problem.observations[keep]
    result = bundle_adjust(cameras, points, ci, pi, obs, fixed_cameras=[0], fix_intrinsics=True)
    assert result.converged
    assert (result.unobserved_cameras, result.unobserved_points, result.points_seen_once) == (1, 1, 1)
    assert torch.equal(result.cameras[5], cameras[5]) and torch.equal(result.points[100], points[100])
    behind = points.clone()
    behind[10] = -behind[10] * 20  # far behind the ring of cameras for some of them
    result = bundle_adjust(cameras, behind, ci, pi, obs, fixed_cameras=[0], fix_intrinsics=True, max_iterations=3)
    assert result.behind_camera > 0 and math.isfinite(result.final_cost)


def test_a_point_at_a_camera_center_is_a_numerical_failure_not_a_crash():
    problem, _ = synthetic_problem(num_cameras=4, num_points=50, noise=0.5, seed=8)
    points, cameras = problem.points.clone(), problem.cameras.clone()
    cameras[int(problem.camera_index[0]), :6] = 0.0  # camera at the origin, unrotated
    points[int(problem.point_index[0])] = 0.0  # and a point exactly there: 0 / 0
    result = bundle_adjust(cameras, points, problem.camera_index, problem.point_index, problem.observations)
    assert result.status == Status.NUMERICAL_FAILURE and "not finite at the start" in result.message
    assert torch.equal(result.cameras, cameras) and torch.equal(result.points, points)


def test_a_point_round_off_from_a_camera_center_does_not_break_the_solve():
    # Nearly at the centre (round-off away): the start is finite, its gradient huge; the cost
    # of the accepted steps must stay finite and never go up.
    problem, _ = synthetic_problem(num_cameras=4, num_points=50, noise=0.5, seed=8)
    points = problem.points.clone()
    c = int(problem.camera_index[0])
    from torch_imgeom import angle_axis_to_rotation_matrix

    R = angle_axis_to_rotation_matrix(problem.cameras[c, :3])
    points[int(problem.point_index[0])] = -(R.T @ problem.cameras[c, 3:6])  # P = R X + t ~ 0
    result = bundle_adjust(problem.cameras, points, problem.camera_index, problem.point_index, problem.observations)
    costs = [h.cost for h in result.history if h.step_is_successful]
    assert all(math.isfinite(c) for c in costs) and costs == sorted(costs, reverse=True)
    assert result.status != Status.NUMERICAL_FAILURE or "not finite" in result.message


# Non-finite candidates, in both loops: tests/test_ba_cpp_loop.py.


# --- bad input -------------------------------------------------------------------------------------


def _args(problem):
    return [problem.cameras, problem.points, problem.camera_index, problem.point_index, problem.observations]


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (
            lambda a: a.__setitem__(
                4, a[4].index_put((torch.tensor([3]),), torch.tensor(float("nan"), dtype=torch.float64))
            ),
            ValueError,
            r"observations row 3 is not finite",
        ),
        (
            lambda a: a.__setitem__(
                0, a[0].index_put((torch.tensor([1]),), torch.tensor(float("inf"), dtype=torch.float64))
            ),
            ValueError,
            r"cameras row 1 is not finite",
        ),
        (lambda a: a.__setitem__(2, a[2] + 100), ValueError, r"has camera_index 10\d, expected 0\.\.4"),
        (lambda a: a.__setitem__(3, a[3].int()), TypeError, r"'point_index' must be an int64 tensor, got torch.int32"),
        (lambda a: a.__setitem__(0, a[0][:, :8]), ValueError, r"'cameras' must have shape \(\*, 9\), got \(5, 8\)"),
        (lambda a: a.__setitem__(1, a[1].float()), TypeError, r"share one dtype"),
        (
            lambda a: a.__setitem__(4, a[4][:-1]),
            ValueError,
            r"'camera_index' must have shape \(\d+,\) like 'observations'",
        ),
    ],
    ids=["nan-observation", "inf-camera", "index-range", "index-dtype", "camera-shape", "mixed-dtype", "lengths"],
)
def test_bad_inputs_are_clear_errors(change, error, match):
    problem, _ = synthetic_problem(num_cameras=5, num_points=40, seed=9)
    args = _args(problem)
    change(args)
    with pytest.raises(error, match=match):
        bundle_adjust(*args)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (
            {"solver": "qr"},
            ValueError,
            r"'solver' must be one of \('dense_schur', 'sparse_schur', 'iterative_schur'\), got 'qr'",
        ),
        ({"loss": "l1"}, ValueError, r"'loss' must be one of"),
        ({"loss": "huber", "loss_scale": 0.0}, ValueError, r"'loss_scale' must be a positive finite number"),
        ({"max_iterations": -1}, ValueError, r"'max_iterations' must be a nonnegative int"),
        ({"function_tolerance": "1e-6"}, ValueError, r"'function_tolerance' must be a nonnegative number"),
        ({"tolerance": 1e-3}, TypeError, r"unexpected keyword argument\(s\) 'tolerance'"),
        ({"camera_model": "pinhole"}, ValueError, r"'camera_model' must be one of \('bal', 'normalized'\)"),
        ({"fixed_cameras": [7]}, ValueError, r"'fixed_cameras' has indices outside 0\.\.4"),
        ({"fixed_points": torch.ones(3, dtype=torch.bool)}, ValueError, r"'fixed_points' as a mask must have shape"),
    ],
)
def test_bad_options_are_clear_errors(kwargs, error, match):
    problem, _ = synthetic_problem(num_cameras=5, num_points=40, seed=9)
    with pytest.raises(error, match=match):
        bundle_adjust(*_args(problem), **kwargs)


def test_fixing_intrinsics_of_a_model_without_them_is_an_error():
    problem, _ = synthetic_problem(num_cameras=5, num_points=40, seed=9)
    with pytest.raises(ValueError, match=r"fix_intrinsics=True, but the normalized camera has no intrinsics"):
        bundle_adjust(problem.cameras[:, :6], *_args(problem)[1:], camera_model="normalized", fix_intrinsics=True)


# --- several processes, and the program users run ---------------------------------------------------


def _rank(rank, world, init, path, solver, out):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        result = bundle_adjust_bal(load_bal(path), solver=solver, distributed=True)
        if rank == 0:
            torch.save(
                {
                    "cost": result.final_cost,
                    "iterations": result.iterations,
                    "points": result.points,
                    "cameras": result.cameras,
                },
                out,
            )
    finally:
        dist.destroy_process_group()


@pytest.mark.heavy
@pytest.mark.parametrize("solver", ["iterative_schur", "dense_schur"])
def test_two_gloo_ranks_give_the_one_process_result(tmp_path, problems, solver):
    import torch.multiprocessing as mp

    out = tmp_path / "rank0.pt"
    mp.spawn(_rank, args=(2, f"file://{tmp_path / 'store'}", str(SHRINK), solver, str(out)), nprocs=2, join=True)
    two = torch.load(out)
    one = bundle_adjust_bal(problems[SHRINK.name], solver=solver)
    assert two["iterations"] == one.iterations
    assert two["cost"] == pytest.approx(one.final_cost, rel=1e-10)
    torch.testing.assert_close(two["points"], one.points, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(two["cameras"], one.cameras, rtol=1e-6, atol=1e-6)


def _example(*args, env=None):
    cmd = [sys.executable, str(ROOT / "examples" / "bal_bundle_adjustment.py"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)


@pytest.mark.heavy
def test_the_example_prints_ceres_style_lines_then_exactly_three(tmp_path):
    run = _example(str(SHRINK), "--fix-intrinsics", "--fix-first-camera", "--plot", str(tmp_path / "ba.png"))
    assert run.returncode == 0, run.stderr
    lines = run.stdout.strip().splitlines()
    assert lines[-3] == "initial cost: 2.345197986e+05"
    assert lines[-2] == "final cost: 3.581163404e+03"
    assert lines[-1].startswith("time: ") and lines[-1].endswith(" s") and float(lines[-1].split()[1]) > 0
    rows = [line for line in lines if line.split() and line.split()[0].isdigit()]
    assert len(rows) == 4 and len(rows[0].split()) == 9  # iteration, cost, change, |g|, |step|, ratio, radius, ls, time
    assert (tmp_path / "ba.png").stat().st_size > 10_000


@pytest.mark.heavy
def test_the_example_under_torchrun_on_two_processes():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        str(ROOT / "examples" / "bal_bundle_adjustment.py"),
        str(SHRINK),
        "--solver",
        "iterative_schur",
        "--quiet",
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.strip().splitlines()
    assert lines[-2] == "final cost: 3.001359330e+03", lines


def test_the_example_says_when_it_did_not_converge_even_quiet():
    """dubrovnik-3-7 with free intrinsics has more unknowns than residuals: Ceres refuses to solve.
    The status is printed with --quiet too, and the exit status says it failed."""
    run = _example(str(DUBROVNIK), "--quiet")
    lines = run.stdout.strip().splitlines()
    assert run.returncode == 1, run.stdout + run.stderr
    assert lines[-4].startswith("TOO_FEW_RESIDUALS: ") and lines[-4].endswith("(0 iterations)"), lines
    assert lines[-3].split()[-1] == lines[-2].split()[-1]  # initial = final cost: nothing was solved


def test_the_example_reads_compressed_files(tmp_path):
    import bz2

    packed = tmp_path / "dubrovnik.txt.bz2"
    packed.write_bytes(bz2.compress(DUBROVNIK.read_bytes()))
    run = _example(str(packed), "--fix-intrinsics", "--fix-first-camera", "--quiet")
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-2] == "final cost: 2.319915272e+00"


def test_write_bal_round_trips(tmp_path):
    problem, _ = synthetic_problem(num_cameras=3, num_points=20, seed=10)
    write_bal(problem, tmp_path / "p.txt")
    again = load_bal(tmp_path / "p.txt")
    for name in ("cameras", "points", "camera_index", "point_index", "observations"):
        assert torch.equal(getattr(again, name), getattr(problem, name)), name


# The peak memory a solve adds, per observation (float64, 3 iterations, fixed intrinsics), in a
# process of its own: the high-water mark reset (/proc/self/clear_refs) after a warm-up solve.
_PEAK_SCRIPT = """
import gc, sys, torch
from torch_imgeom.ba import bundle_adjust_bal, synthetic_problem
def status(key):
    return next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith(key))
problem, _ = synthetic_problem(num_cameras=20, num_points=25000, seed=4)
small, _ = synthetic_problem(num_cameras=3, num_points=30, seed=4)
settings = dict(fix_intrinsics=True, fixed_cameras=[0], solver=sys.argv[1], max_iterations=3)
bundle_adjust_bal(small, **settings)
gc.collect()
before = status("VmRSS")
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")
bundle_adjust_bal(problem, **settings)
print((status("VmHWM") - before) / problem.num_observations)
"""


@pytest.mark.heavy
@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="needs Linux's /proc/self/clear_refs")
@pytest.mark.parametrize(
    "solver, bound",
    [
        # the C++ loop: one Jacobian (2 x 9 doubles: 144 bytes), residuals and predictions (32)
        # and the structure's index arrays (25), measured 208-230 (315-345 while the behind-camera
        # count gathered every observation's camera, 96 more); a second Jacobian is 144 more, and
        # holding an unscaled and a scaled Jacobian and projecting every observation at once, as
        # it did, 720 or more
        ("iterative_schur", 330),
        # the Python loop: its linearization makes the full Jacobian, its tangent columns and the
        # loss-corrected copies (about 420), measured 482-493 (583 with the gather); with the old
        # step's Jacobians alive, 830 with the gather, about 734 without
        ("sparse_schur", 620),
    ],
)
def test_a_solve_s_peak_memory_holds_one_linearization(solver, bound):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run(
        [sys.executable, "-c", _PEAK_SCRIPT, solver], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600
    )
    assert run.returncode == 0, run.stderr
    per_observation = float(run.stdout.split()[-1])
    assert 0 < per_observation < bound, f"{solver}: {per_observation:.0f} bytes per observation"
