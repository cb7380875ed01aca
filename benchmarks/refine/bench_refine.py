"""Benchmark: batched pose refinement against per-problem solvers.

    python benchmarks/refine/bench_refine.py [--sizes 100 1000 10000] [--points 100] [--max-jacrev B] [--quick]
        [--output results_refine.md] [--targets-json PATH] [--threads 1] [--repeats 3]

B synthetic cameras x 100 points (examples/pose_refinement.py, Gaussian noise 1e-3 in
normalized image units, no outliers), float64, the same starting poses for every method:

- ``refine_pose`` (this library's batched Levenberg-Marquardt, analytic Jacobians), on the
  C++ path (when built) and on the pure-torch path;
- the same solver with Jacobians from ``torch.func.vmap(torch.func.jacrev(...))`` and from
  ``torch.func.vmap(torch.func.jacfwd(...))`` of the autograd ops;
- ``scipy.optimize.least_squares(method="lm")`` (MINPACK) over the problems one by one, with
  the analytic Jacobian of one problem from ``torch_imgeom.jacobians``;
- COLMAP's ``pycolmap.refine_absolute_pose`` (Ceres) over the problems one by one, a PINHOLE
  camera with unit focal length and zero principal point (normalized coordinates);
- theseus's batched Levenberg-Marquardt (``th.LevenbergMarquardt``, ``th.CholeskyDenseSolver``,
  ``vectorize=True``): one ``th.SE3`` variable batched over the B cameras, one cost function per
  point (batched over the cameras; the vectorizer evaluates the 100 of them as one), each a
  ``th.RobustCostFunction`` with a Cauchy loss. theseus 0.2.3 ships no Cauchy loss (Huber,
  Welsch, Hinge, Geman-McClure), so it is a ``th.RobustLoss`` subclass, the library's own
  extension point: rho(s) = a^2 log(1 + s / a^2), weight rho'(s) = 1 / (1 + s / a^2), the loss of
  Ceres and of this solver. Jacobians by hand, from theseus's own ``SE3.transform_from``
  Jacobian (theseus's retraction) and the dehomogenization: theseus's idiomatic fast way, as in
  its ``th.eb.Reprojection``; its ``th.AutoDiffCostFunction`` (``autograd_mode="vmap"``) gives
  the same answer about 20x slower (3.2 s against 0.14 s at B = 100). The time is the solve
  (``objective.update`` and ``optimize``); building the objective (100 cost functions and the
  vectorizer, reusable for every batch of that size) is timed apart and given in the notes.

Like for like: COLMAP's refine_absolute_pose always puts a Cauchy loss on each point's
2-residual block (``ceres::CauchyLoss(loss_function_scale)``); a huge scale does not make it
least squares, since Ceres evaluates log(1 + s / a^2) in plain double and rounds it to 0. So
the main comparison uses that loss everywhere, with a = 1e-2 (about 10 px at f = 1000,
noise 1e-3). scipy's "lm" has no robust loss: it runs least squares and is compared with
this solver on least squares. Tolerances: this solver uses Ceres's defaults (function 1e-6,
parameter 1e-8) with gradient 1e-10; COLMAP's Ceres gets the same (function and parameter at
Ceres's defaults, which pycolmap does not expose; gradient 1e-10, 100 iterations); theseus gets
the function tolerance as its relative error tolerance (1e-6; absolute 1e-10, its default),
100 iterations, adaptive damping on the diagonal of J^T J (ellipsoidal, as Ceres's LM) from
1e-4 (Ceres's initial trust region radius 1e4); scipy gets ftol = xtol = gtol = 1e-10. Final
costs are recomputed here with one function per loss and compared with this solver's on the C++
path (largest relative difference of any camera).
Every method runs on one thread (``--threads``) so the per-problem loops are like for like.
A method whose time, predicted linearly from the previous B, would pass its limit (theseus:
60 s) is skipped at that B with a note.

Writes benchmarks/refine/results_refine.md (``--output``, with its targets table) and
refine_time_vs_B.png beside it; ``--targets-json`` also writes the target rows for ops/bench_ops.py.
"""

import argparse
import importlib.metadata
import json
import math
import os
import pathlib
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

import torch_imgeom
from torch_imgeom import jacobians
from torch_imgeom.refine import levenberg_marquardt, refine_pose

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "examples"))
from pose_refinement import jacrev_pose_residuals, make_pose_problems  # noqa: E402

sys.path.insert(0, str(HERE.parent))  # benchmarks/: harness.py, targets.py
from targets import target_row  # noqa: E402

TOLERANCES = {"function_tolerance": 1e-6, "gradient_tolerance": 1e-10, "parameter_tolerance": 1e-8}
MAX_ITERATIONS = 100
CAUCHY_SCALE = 1e-2
CAUCHY = {"loss": "cauchy", "loss_scale": CAUCHY_SCALE}
LEAST_SQUARES = {"loss": "trivial"}
THESEUS_MAX_SECONDS = 60.0  # skip theseus at a B where it would take longer (predicted from the B before)
THESEUS_DAMPING = 1e-4  # 1 / Ceres's initial_trust_region_radius (1e4)
THESEUS_BUILD_SECONDS: dict[int, float] = {}  # B -> seconds to build the objective and the optimizer
# The refinement targets: refine_pose at B = 10,000 >= 10x faster than COLMAP's loop and
# than theseus, and at most 2 ms at B = 100.
TARGET_B = 10_000
TARGET_SPEEDUP = 10.0
LATENCY_B = 100
LATENCY_TARGET = 2e-3
LATENCY_RUNS = 21  # the latency is the median of this many solves at B = LATENCY_B (each about ms)


def costs_at(R, t, X, x, loss):
    """Ceres's cost per camera, 0.5 * sum rho(|r_i|^2), for rotation matrices R (B, 3, 3) and t (B, 3)."""
    P = torch.cat([R, t.unsqueeze(-1)], -1)
    Xh = torch.cat([X, torch.ones_like(X[..., :1])], -1)
    r = torch_imgeom.project_points(P[:, None], Xh) - x
    s = (r * r).sum(-1)
    if loss["loss"] == "cauchy":
        a2 = loss["loss_scale"] ** 2
        s = a2 * torch.log1p(s / a2)
    return 0.5 * s.sum(-1)


def from_omega(omega, t, X, x, loss):
    return costs_at(torch_imgeom.angle_axis_to_rotation_matrix(omega), t, X, x, loss)


def run_ours(p, backend, loss):
    with torch_imgeom.use_backend(backend):
        start = time.perf_counter()
        result = refine_pose(p["omega0"], p["t0"], p["X"], p["x"], max_iterations=MAX_ITERATIONS, **loss, **TOLERANCES)
        seconds = time.perf_counter() - start
    return seconds, from_omega(result.omega, result.t, p["X"], p["x"], loss), int(result.converged.sum())


def jacfwd_pose_residuals(X, x):
    def one_camera(pose, points, observed):
        return (torch_imgeom.project_points_normalized(pose[:3], pose[3:], points) - observed).flatten()

    jacobian = torch.func.vmap(torch.func.jacfwd(one_camera))
    residual = torch.func.vmap(one_camera)

    def residuals(params, index):
        return residual(params, X[index], x[index]), jacobian(params, X[index], x[index])

    return residuals


def run_autodiff(p, make_residuals, loss):
    x0 = torch.cat([p["omega0"], p["t0"]], -1)
    with torch_imgeom.use_backend("auto"):
        start = time.perf_counter()
        result = levenberg_marquardt(
            make_residuals(p["X"], p["x"]),
            x0,
            residual_block_size=2,
            indexed=True,
            max_iterations=MAX_ITERATIONS,
            **loss,
            **TOLERANCES,
        )
        seconds = time.perf_counter() - start
    converged = int(result.converged.sum())
    return seconds, from_omega(result.x[:, :3], result.x[:, 3:], p["X"], p["x"], loss), converged


def run_scipy(p, loss):
    from scipy.optimize import least_squares

    B = p["X"].shape[0]
    omegas, ts = [], []
    converged = 0
    start = time.perf_counter()
    for k in range(B):
        X, x = p["X"][k], p["x"][k]

        def fun(params, X=X, x=x):
            pose = torch.from_numpy(params)
            return (torch_imgeom.project_points_normalized(pose[:3], pose[3:], X) - x).flatten().numpy()

        def jac(params, X=X):
            pose = torch.from_numpy(params)
            _, J_omega, J_t, _ = jacobians.project_points_normalized(pose[:3], pose[3:], X)
            return torch.cat([J_omega, J_t], -1).flatten(0, 1).numpy()

        x0 = torch.cat([p["omega0"][k], p["t0"][k]]).numpy()
        sol = least_squares(fun, x0, jac=jac, method="lm", ftol=1e-10, xtol=1e-10, gtol=1e-10)
        converged += int(sol.status > 0)
        omegas.append(sol.x[:3])
        ts.append(sol.x[3:])
    seconds = time.perf_counter() - start
    omega = torch.from_numpy(np.stack(omegas))
    t = torch.from_numpy(np.stack(ts))
    return seconds, from_omega(omega, t, p["X"], p["x"], loss), converged


def run_colmap(p, loss):
    import pycolmap

    B, N = p["X"].shape[:2]
    camera = pycolmap.Camera(model="PINHOLE", width=2, height=2, params=[1.0, 1.0, 0.0, 0.0])
    options = pycolmap.AbsolutePoseRefinementOptions()
    options.gradient_tolerance = TOLERANCES["gradient_tolerance"]
    options.max_num_iterations = MAX_ITERATIONS
    options.loss_function_scale = loss["loss_scale"]
    inliers = np.ones((N, 1), dtype=bool)
    X_np, x_np = p["X"].numpy(), p["x"].numpy()
    omega0, t0 = p["omega0"].numpy(), p["t0"].numpy()
    Rs, ts = [], []
    converged = 0
    start = time.perf_counter()
    for k in range(B):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(omega0[k]), t0[k])
        out = pycolmap.refine_absolute_pose(pose, x_np[k], X_np[k], inliers, camera, options)
        if out is None:
            Rs.append(np.full((3, 3), np.nan))
            ts.append(np.full(3, np.nan))
            continue
        converged += 1
        Rs.append(out["cam_from_world"].rotation.matrix())
        ts.append(out["cam_from_world"].translation)
    seconds = time.perf_counter() - start
    R, t = torch.from_numpy(np.stack(Rs)), torch.from_numpy(np.stack(ts))
    return seconds, costs_at(R, t, p["X"], p["x"], loss), converged


def _theseus_classes(th):
    """The Cauchy loss and the normalized reprojection cost, as theseus classes (built once)."""

    class CauchyLoss(th.RobustLoss):
        """Ceres's CauchyLoss on the squared norm s with theseus's radius = a^2: a^2 log(1 + s / a^2)."""

        @staticmethod
        def _evaluate_impl(x, radius):
            return radius * torch.log1p(x / radius)

        @staticmethod
        def _linearize_impl(x, radius):
            return 1.0 / (1.0 + x / radius)

    class NormalizedReprojection(th.CostFunction):
        """(R X + t)_xy / (R X + t)_z - x for an SE3 pose (optimized), a world point and its observation."""

        def __init__(self, pose, point, observed, name=None):
            super().__init__(th.ScaleCostWeight(torch.tensor(1.0, dtype=pose.dtype)), name=name)
            self.pose, self.point, self.observed = pose, point, observed
            self.register_optim_vars(["pose"])
            self.register_aux_vars(["point", "observed"])

        def error(self):
            P = self.pose.transform_from(self.point).tensor
            return P[:, :2] / P[:, 2:] - self.observed.tensor

        def jacobians(self):
            J: list[torch.Tensor] = []
            P = self.pose.transform_from(self.point, jacobians=J).tensor  # J[0]: (B, 3, 6) in theseus's tangent
            inv_z = 1.0 / P[:, 2:]
            projected = P[:, :2] * inv_z
            J_pose = (J[0][:, :2] - projected.unsqueeze(2) * J[0][:, 2:3]) * inv_z.unsqueeze(2)
            return [J_pose], projected - self.observed.tensor

        def dim(self):
            return 2

        def _copy_impl(self, new_name=None):
            return NormalizedReprojection(self.pose.copy(), self.point.copy(), self.observed.copy(), name=new_name)

    return CauchyLoss, NormalizedReprojection


def run_theseus(p, loss, th, classes):
    """theseus LM + dense Cholesky, vectorized, on all B cameras at once; seconds of the solve."""
    CauchyLoss, NormalizedReprojection = classes
    B, N = p["X"].shape[:2]
    dtype = p["X"].dtype
    start = time.perf_counter()
    R0 = th.SO3.exp_map(p["omega0"]).tensor
    pose = th.SE3(tensor=torch.cat([R0, p["t0"].unsqueeze(-1)], -1), name="pose")
    log_radius = th.Variable(torch.full((1, 1), math.log(loss["loss_scale"] ** 2), dtype=dtype), name="log_radius")
    objective = th.Objective(dtype=dtype)
    for i in range(N):
        point = th.Point3(tensor=p["X"][:, i].contiguous(), name=f"X{i}")
        observed = th.Point2(tensor=p["x"][:, i].contiguous(), name=f"x{i}")
        cost = NormalizedReprojection(pose, point, observed, name=f"reprojection{i}")
        objective.add(th.RobustCostFunction(cost, CauchyLoss, log_radius, name=f"cauchy{i}"))
    optimizer = th.LevenbergMarquardt(
        objective,
        linear_solver_cls=th.CholeskyDenseSolver,
        vectorize=True,
        max_iterations=MAX_ITERATIONS,
        rel_err_tolerance=TOLERANCES["function_tolerance"],
        abs_err_tolerance=1e-10,
    )
    THESEUS_BUILD_SECONDS[B] = time.perf_counter() - start
    start = time.perf_counter()
    with torch.no_grad():
        objective.update({"pose": pose.tensor})
        info = optimizer.optimize(damping=THESEUS_DAMPING, adaptive_damping=True, ellipsoidal_damping=True)
    seconds = time.perf_counter() - start
    T = pose.tensor
    converged = int((info.status == th.NonlinearOptimizerStatus.CONVERGED).sum())
    return seconds, costs_at(T[:, :, :3], T[:, :, 3], p["X"], p["x"], loss), converged


def cpu_seconds():
    """(wall, busy CPU seconds of the whole machine incl. steal, CPU seconds of this process), or None."""
    try:
        fields = [int(x) for x in pathlib.Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except (OSError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields
    own = os.times()
    return (
        time.perf_counter(),
        (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK"),
        (own.user + own.system),
    )


def others_cores(start):
    """Cores used on average by everything but this process since start (other jobs, the hypervisor)."""
    end = cpu_seconds()
    if start is None or end is None or end[0] <= start[0]:
        return None
    return max(0.0, ((end[1] - start[1]) - (end[2] - start[2])) / (end[0] - start[0]))


@dataclass
class Method:
    key: str  # "ours" (the reference of the Cauchy loss), "ours_torch", "jacrev", "jacfwd", "colmap", ...
    name: str
    loss: str
    run: Callable
    max_batch: int | None = None  # not run above this B
    max_seconds: float | None = None  # not run where the time predicted from the B before is above this


PEER_KEYS = ("colmap", "theseus", "scipy")
MISSING: list[str] = []  # peers that could not be imported, with the reason
MISSING_ROWS: list[tuple[str, str]] = []  # (method name, loss) of those peers: their rows show "-"


def available_methods(max_jacrev):
    """The methods to time (Method); the first of each loss is its reference."""
    cpp = torch_imgeom.has_cpp_extension()
    fast = "cpp" if cpp else "torch"
    fast_name = "C++ path" if cpp else "torch path"
    if not cpp:
        MISSING.append(
            f"the C++ extension ({torch_imgeom.cpp_extension_error()}): refine_pose is timed on the torch path"
        )
        print(f"WARNING: {MISSING[-1]}")
    methods = [Method("ours", f"analytic, {fast_name}", "Cauchy", lambda p: run_ours(p, fast, CAUCHY))]
    if cpp:
        methods.append(Method("ours_torch", "analytic, torch path", "Cauchy", lambda p: run_ours(p, "torch", CAUCHY)))
    methods += [
        Method(
            "jacrev", "vmap(jacrev)", "Cauchy", lambda p: run_autodiff(p, jacrev_pose_residuals, CAUCHY), max_jacrev
        ),
        Method("jacfwd", "vmap(jacfwd)", "Cauchy", lambda p: run_autodiff(p, jacfwd_pose_residuals, CAUCHY)),
    ]
    try:
        import pycolmap

        name = f"pycolmap {pycolmap.__version__} refine_absolute_pose, one by one"
        methods.append(Method("colmap", name, "Cauchy", lambda p: run_colmap(p, CAUCHY)))
    except ImportError as error:
        MISSING.append(f"pycolmap not available ({error}); `pip install pycolmap==4.2.1` to include COLMAP")
        MISSING_ROWS.append(("pycolmap refine_absolute_pose, one by one (not installed)", "Cauchy"))
        print(MISSING[-1])
    try:
        import theseus as th

        classes = _theseus_classes(th)
        name = f"theseus {importlib.metadata.version('theseus-ai')} LM, CholeskyDenseSolver, vectorized"
        methods.append(
            Method(
                "theseus",
                name,
                "Cauchy",
                lambda p: run_theseus(p, CAUCHY, th, classes),
                max_seconds=THESEUS_MAX_SECONDS,
            )
        )
    except Exception as error:  # theseus's import pulls optional native pieces: any failure means "not here"
        MISSING.append(f"theseus not available ({type(error).__name__}: {error}); see the Makefile's bench install")
        MISSING_ROWS.append(("theseus LM (not installed)", "Cauchy"))
        print(MISSING[-1])
    methods += [
        Method("ours_ls", f"analytic, {fast_name}", "least squares", lambda p: run_ours(p, fast, LEAST_SQUARES)),
        Method("scipy", "scipy least_squares lm, one by one", "least squares", lambda p: run_scipy(p, LEAST_SQUARES)),
    ]
    return methods


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1_000, 10_000])
    parser.add_argument("--points", type=int, default=100)
    parser.add_argument(
        "--max-jacrev",
        type=int,
        default=1_000,
        help="largest B for the jacrev variant (default %(default)s; B = 10,000 takes 13 minutes and says the same)",
    )
    parser.add_argument("--quick", action="store_true", help="B = 100 only, one run each (the latency: a median of 21)")
    parser.add_argument("--output", type=pathlib.Path, default=HERE / "results_refine.md")
    parser.add_argument(
        "--targets-json", type=pathlib.Path, help="also write the target rows here (for ops/bench_ops.py)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs for runs under 20 s")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    for path in (args.output, args.targets_json):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
    sizes = [LATENCY_B] if args.quick else args.sizes
    repeats = 1 if args.quick else args.repeats
    methods = available_methods(args.max_jacrev)
    warm = make_pose_problems(4, args.points, outlier_fraction=0.0, seed=99)  # first-call costs
    latency = None
    if LATENCY_B in sizes:
        # The latency target on its own timing, first: after one warm-up solve, before any other method
        # has run in this process (the same build measured 1.28 ms here, 1.40 ms after one scipy solve,
        # 2.01 ms after every method's warm-up). The median of LATENCY_RUNS solves of one problem set.
        p = make_pose_problems(LATENCY_B, args.points, outlier_fraction=0.0, seed=LATENCY_B)
        ours = next(m for m in methods if m.key == "ours")
        ours.run(warm)
        runs = sorted(ours.run(p)[0] for _ in range(LATENCY_RUNS))
        latency = (runs[len(runs) // 2], runs[0], runs[-1])
        print(
            f"B = {LATENCY_B:>6}: {ours.name} latency over {LATENCY_RUNS} runs: median {latency[0] * 1e3:.2f} ms "
            f"(min {latency[1] * 1e3:.2f}, max {latency[2] * 1e3:.2f})",
            flush=True,
        )
    # Warm up every path once (first-call costs: imports, the C++ library, vmap tracing).
    for method in list(methods):
        if method.key not in PEER_KEYS:
            method.run(warm)  # this solver's own paths: a failure is a bug, not a missing peer
            continue
        try:
            method.run(warm)
        except Exception as error:  # a peer that is installed but cannot run: "-" and the reason
            MISSING.append(f"{method.name} raised in its warm-up ({type(error).__name__}: {error})")
            MISSING_ROWS.append((f"{method.name} (raised)", method.loss))
            print(MISSING[-1])
            methods.remove(method)

    load_start = os.getloadavg()
    cpu_start = cpu_seconds()
    table = {}  # (method key, B) -> (seconds, cost difference, converged, total cost, time ratio)
    skipped = {}  # (method key, B) -> why
    for B in sizes:
        p = make_pose_problems(B, args.points, outlier_fraction=0.0, seed=B)
        reference = {}
        for method in methods:
            if method.max_batch is not None and method.max_batch < B:
                continue
            before = [b for b in sizes if b < B and (method.key, b) in table]
            if method.max_seconds is not None and before:
                predicted = table[(method.key, before[-1])][0] * B / before[-1]
                if predicted > method.max_seconds:
                    limit = f"(limit {method.max_seconds:.0f} s)"
                    skipped[(method.key, B)] = f"skipped: {predicted:.0f} s predicted from B = {before[-1]:,} {limit}"
                    print(f"B = {B:>6}: {method.name} ({method.loss}) {skipped[(method.key, B)]}", flush=True)
                    continue
            print(f"B = {B:>6}: {method.name} ({method.loss}) ...", flush=True, end=" ")
            seconds, costs, converged = method.run(p)
            # Best of --repeats for the quick runs: this machine is shared, single runs are noisy.
            for _ in range(repeats - 1 if seconds < 20.0 else 0):
                seconds = min(seconds, method.run(p)[0])
            ref_costs, ref_seconds = reference.setdefault(method.loss, (costs, seconds))
            rel = float(((costs - ref_costs).abs() / ref_costs).max())
            table[(method.key, B)] = (seconds, rel, converged, float(costs.sum()), seconds / ref_seconds)
            print(
                f"{seconds:.3f} s ({seconds / ref_seconds:.1f}x), total cost {float(costs.sum()):.9e}, "
                f"largest relative cost difference {rel:.1e}, converged {converged}/{B}",
                flush=True,
            )
    loads = (load_start, os.getloadavg(), others_cores(cpu_start))
    targets = target_rows(table, methods, sizes, args.threads, latency)
    write_results(args.output, table, skipped, methods, sizes, args.points, loads, targets, repeats)
    plot(args.output.parent / "refine_time_vs_B.png", table, methods, sizes)
    if args.targets_json is not None:
        args.targets_json.write_text(json.dumps(targets, indent=1))
    return 0


def target_rows(table, methods, sizes, threads, latency=None):
    """refine_pose (C++ path when built, Cauchy) against COLMAP's loop and theseus at B = 10,000, and at B = 100."""
    names = {m.key: m.name for m in methods}
    on = f"{threads} thread{'s' if threads > 1 else ''}"
    rows = []
    measured = [B for B in sizes if ("ours", B) in table]
    B = TARGET_B if TARGET_B in measured else max(measured)
    at = f"B = {B:,} x 100 points" + ("" if B == TARGET_B else f" (B = {TARGET_B:,} not run: the largest B run)")
    ours = table[("ours", B)][0]
    for key, peer in (("colmap", "COLMAP refine_absolute_pose loop"), ("theseus", "theseus LM")):
        what = f"refine_pose vs {peer}, {at}, {on}"
        goal = f">= {TARGET_SPEEDUP:g}x"
        if (key, B) not in table:
            why = "not available (see the notes)" if key not in names else "not run at this B (see the notes)"
            rows.append(target_row(what, goal, why, None, None))
            continue
        theirs = table[(key, B)][0]
        rows.append(
            target_row(
                what,
                goal,
                f"{peer} {theirs:.3f} s, refine_pose {ours:.3f} s",
                theirs / ours,
                theirs / ours >= TARGET_SPEEDUP,
                evaluated=B == TARGET_B,
            )
        )
    what = f"refine_pose latency, B = {LATENCY_B} x 100 points, {on}"
    goal = f"<= {LATENCY_TARGET * 1e3:g} ms"
    if latency is not None:
        seconds, fastest, slowest = latency
        measured = f"median {seconds * 1e3:.2f} ms of {LATENCY_RUNS} (min {fastest * 1e3:.2f}, max {slowest * 1e3:.2f})"
        rows.append(target_row(what, goal, measured, seconds / LATENCY_TARGET, seconds <= LATENCY_TARGET))
    else:
        rows.append(target_row(what, goal, f"B = {LATENCY_B} not run", None, None))
    return rows


def write_results(path, table, skipped, methods, sizes, points, loads, targets, repeats):
    best = f"best of {repeats} for runs under 20 s (one run above)" if repeats > 1 else "one run each"
    lines = [
        "## Batched pose refinement (`benchmarks/refine/bench_refine.py`)",
        "",
        f"B cameras x {points} points, float64, noise 1e-3 (normalized units), the same starts for every "
        f"method; {platform.machine()}, {torch.get_num_threads()} torch thread(s), torch {torch.__version__}. "
        f"Times are wall-clock seconds, {best}, side by side in one process; the ratio is against this "
        'solver with analytic Jacobians on the same loss (first row of each loss). "cost diff" is the '
        "largest relative difference of any camera's final cost from that row's.",
        "",
        "| method | loss | " + " | ".join(f"B = {B:,}" for B in sizes) + " |",
        "|---|---|" + "---|" * len(sizes),
    ]
    for method in methods:
        cells = []
        for B in sizes:
            if (method.key, B) not in table:
                cells.append(skipped.get((method.key, B), "not run"))
                continue
            seconds, rel, converged, _, ratio = table[(method.key, B)]
            cells.append(f"{seconds:.3f} s ({ratio:.1f}x), cost diff {rel:.0e}, {converged}/{B} conv.")
        lines.append(f"| {method.name} | {method.loss} | " + " | ".join(cells) + " |")
    lines += [f"| {name} | {loss} | " + " | ".join("-" for _ in sizes) + " |" for name, loss in MISSING_ROWS]
    lines += [
        "",
        "### Targets (refinement)",
        "",
        "| what | target | measured | ratio | met |",
        "|---|---|---|---|---|",
        *(f"| {t['what']} | {t['target']} | {t['measured']} | {t['ratio']} | {t['met']} |" for t in targets),
        "",
        "(refine_pose: this solver on the C++ path when built, Cauchy loss; the ratio of a `<=` target is the "
        "measured value over the target.)",
        "",
        "Settings: this solver: function tolerance 1e-6, gradient 1e-10, parameter 1e-8, at most 100 "
        "iterations (Ceres's defaults but the gradient tolerance), Cauchy loss a = 1e-2 on each point's "
        "2-residual block. COLMAP: `gradient_tolerance = 1e-10`, `max_num_iterations = 100`, "
        "`loss_function_scale = 1e-2` (its Cauchy loss, always on), Ceres's default function and parameter "
        "tolerances (pycolmap does not expose them). scipy (no robust loss with 'lm'): `method='lm'`, "
        "`ftol = xtol = gtol = 1e-10`, analytic Jacobian per problem. The autodiff rows run the same solver "
        "with Jacobians from `torch.func.vmap(torch.func.jacrev(...))` / `jacfwd` of the autograd ops.",
        "",
        "theseus: `th.LevenbergMarquardt(vectorize=True, linear_solver_cls=th.CholeskyDenseSolver)`, one "
        "`th.SE3` variable batched over the B cameras (a dense 6 x 6 system per camera), one "
        "`th.RobustCostFunction` per point, batched over the cameras (the vectorizer evaluates the 100 as one "
        "batch). The loss is Cauchy, a = 1e-2, on each point's 2-residual block, like the others: theseus "
        "0.2.3 has robust costs but no Cauchy loss (Huber, Welsch, Hinge, Geman-McClure), so it is a "
        "`th.RobustLoss` subclass (rho(s) = a^2 log(1 + s / a^2), weight 1 / (1 + s / a^2)). Jacobians by "
        "hand from theseus's `SE3.transform_from` Jacobian and the dehomogenization (the idiomatic fast way, "
        "as theseus's `th.eb.Reprojection`; `th.AutoDiffCostFunction` with `autograd_mode='vmap'` was about "
        "20x slower at B = 100). `rel_err_tolerance = 1e-6` (the function tolerance), `abs_err_tolerance = "
        "1e-10`, 100 iterations, `adaptive_damping=True`, `ellipsoidal_damping=True` (damping on diag J^T J, "
        f"as Ceres's LM), initial damping {THESEUS_DAMPING:g} (1 / Ceres's initial trust region radius). "
        "theseus counts a camera converged when its cost changes by less than the tolerances, and a rejected "
        "step changes nothing: its `conv.` count is of that rule. The time is the solve, `objective.update` "
        "and `optimize`; building the objective and the optimizer is apart"
        + (
            " ("
            + ", ".join(f"{s:.2f} s at B = {B:,}" for B, s in sorted(THESEUS_BUILD_SECONDS.items()) if B in sizes)
            + ")"
            if any(B in sizes for B in THESEUS_BUILD_SECONDS)
            else ""
        )
        + f"; at a B where its time predicted from the B before is over {THESEUS_MAX_SECONDS:.0f} s it is skipped.",
        "",
        *(f"Not available: {why}" for why in MISSING),
        *([""] if MISSING else []),
        f"Machine load (1, 5, 15-minute load averages; the cores are shared with other jobs): "
        f"{', '.join(f'{x:.2f}' for x in loads[0])} at the start, {', '.join(f'{x:.2f}' for x in loads[1])} at "
        "the end of this run; other jobs used "
        + ("an unknown number of" if loads[2] is None else f"{loads[2]:.2f}")
        + f" of the {os.cpu_count()} cores on average during it (/proc/stat, less this process). "
        "Load moves the ratios: compare rows of one run only.",
        "",
        "![time against B](refine_time_vs_B.png)",
        "",
    ]
    path.write_text("\n".join(lines))
    print(f"wrote {path}")


def plot(path, table, methods, sizes):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not available: no plot")
        return
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for method in methods:
        Bs = [B for B in sizes if (method.key, B) in table]
        ax.loglog(Bs, [table[(method.key, B)][0] for B in Bs], "o-", label=f"{method.name} ({method.loss})")
    ax.set_xlabel("B (cameras, 100 points each)")
    ax.set_ylabel("wall time (s)")
    ax.set_title("Pose refinement: time against batch size (float64, CPU)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
