"""Benchmark: batched pose refinement against per-problem solvers.

    python benchmarks/bench_refine.py [--sizes 100 1000 10000] [--points 100] [--max-jacrev B] [--quick]

B synthetic cameras x 100 points (examples/pose_refinement.py, Gaussian noise 1e-3 in
normalized image units, no outliers), float64, the same starting poses for every method:

- ``refine_pose`` (this library's batched Levenberg-Marquardt, analytic Jacobians), on the
  C++ path (when built) and on the pure-torch path;
- the same solver with Jacobians from ``torch.func.vmap(torch.func.jacrev(...))`` and from
  ``torch.func.vmap(torch.func.jacfwd(...))`` of the autograd ops;
- ``scipy.optimize.least_squares(method="lm")`` (MINPACK) over the problems one by one, with
  the analytic Jacobian of one problem from ``torch_imgeom.jacobians``;
- COLMAP's ``pycolmap.refine_absolute_pose`` (Ceres) over the problems one by one, a PINHOLE
  camera with unit focal length and zero principal point (normalized coordinates).

Like for like: COLMAP's refine_absolute_pose always puts a Cauchy loss on each point's
2-residual block (``ceres::CauchyLoss(loss_function_scale)``); a huge scale does not make it
least squares, since Ceres evaluates log(1 + s / a^2) in plain double and rounds it to 0. So
the main comparison uses that loss everywhere, with a = 1e-2 (about 10 px at f = 1000,
noise 1e-3). scipy's "lm" has no robust loss: it runs least squares and is compared with
this solver on least squares. Tolerances: this solver uses Ceres's defaults (function 1e-6,
parameter 1e-8) with gradient 1e-10; COLMAP's Ceres gets the same (function and parameter at
Ceres's defaults, which pycolmap does not expose; gradient 1e-10, 100 iterations); scipy gets
ftol = xtol = gtol = 1e-10. Final costs are recomputed here with one function per loss and
compared with this solver's on the C++ path (largest relative difference of any camera).
Every method runs on one thread (``--threads``) so the per-problem loops are like for like.

Writes benchmarks/results_refine.md and benchmarks/refine_time_vs_B.png.
"""

import argparse
import os
import pathlib
import platform
import sys
import time

import numpy as np
import torch

import torch_imgeom
from torch_imgeom import jacobians
from torch_imgeom.refine import levenberg_marquardt, refine_pose

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))
from pose_refinement import jacrev_pose_residuals, make_pose_problems  # noqa: E402

TOLERANCES = {"function_tolerance": 1e-6, "gradient_tolerance": 1e-10, "parameter_tolerance": 1e-8}
MAX_ITERATIONS = 100
CAUCHY_SCALE = 1e-2
CAUCHY = {"loss": "cauchy", "loss_scale": CAUCHY_SCALE}
LEAST_SQUARES = {"loss": "trivial"}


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


def available_methods(max_jacrev):
    """(name, loss name, run, largest B or None); the first of each loss is its reference."""
    cpp = torch_imgeom.has_cpp_extension()
    fast = "cpp" if cpp else "torch"
    fast_name = "C++ path" if cpp else "torch path"
    methods = [(f"analytic, {fast_name}", "Cauchy", lambda p: run_ours(p, fast, CAUCHY), None)]
    if cpp:
        methods.append(("analytic, torch path", "Cauchy", lambda p: run_ours(p, "torch", CAUCHY), None))
    methods += [
        ("vmap(jacrev)", "Cauchy", lambda p: run_autodiff(p, jacrev_pose_residuals, CAUCHY), max_jacrev),
        ("vmap(jacfwd)", "Cauchy", lambda p: run_autodiff(p, jacfwd_pose_residuals, CAUCHY), None),
    ]
    try:
        import pycolmap

        name = f"pycolmap {pycolmap.__version__} refine_absolute_pose, one by one"
        methods.append((name, "Cauchy", lambda p: run_colmap(p, CAUCHY), None))
    except ImportError as error:
        print(f"pycolmap not available ({error}); `pip install pycolmap` to include COLMAP")
    methods += [
        (f"analytic, {fast_name}", "least squares", lambda p: run_ours(p, fast, LEAST_SQUARES), None),
        ("scipy least_squares lm, one by one", "least squares", lambda p: run_scipy(p, LEAST_SQUARES), None),
    ]
    return methods


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1_000, 10_000])
    parser.add_argument("--points", type=int, default=100)
    parser.add_argument("--max-jacrev", type=int, default=10_000, help="largest B for the jacrev variant")
    parser.add_argument("--quick", action="store_true", help="B = 20 and 200 only (a smoke run)")
    parser.add_argument("--output", type=pathlib.Path, default=HERE / "results_refine.md")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs for runs under 20 s")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    sizes = [20, 200] if args.quick else args.sizes
    methods = available_methods(args.max_jacrev)
    # Warm up every path once (first-call costs: imports, the C++ library, vmap tracing).
    warm = make_pose_problems(4, args.points, outlier_fraction=0.0, seed=99)
    for _, _, run, _ in methods:
        run(warm)

    load_start = os.getloadavg()[0]
    table = {}  # (method, loss, B) -> (seconds, cost difference, converged, total cost, time ratio)
    for B in sizes:
        p = make_pose_problems(B, args.points, outlier_fraction=0.0, seed=B)
        reference = {}
        for name, loss, run, limit in methods:
            if limit is not None and limit < B:
                continue
            print(f"B = {B:>6}: {name} ({loss}) ...", flush=True, end=" ")
            seconds, costs, converged = run(p)
            # Best of --repeats for the quick runs: this machine is shared, single runs are noisy.
            for _ in range(args.repeats - 1 if seconds < 20.0 else 0):
                seconds = min(seconds, run(p)[0])
            ref_costs, ref_seconds = reference.setdefault(loss, (costs, seconds))
            rel = float(((costs - ref_costs).abs() / ref_costs).max())
            table[(name, loss, B)] = (seconds, rel, converged, float(costs.sum()), seconds / ref_seconds)
            print(
                f"{seconds:.3f} s ({seconds / ref_seconds:.1f}x), total cost {float(costs.sum()):.9e}, "
                f"largest relative cost difference {rel:.1e}, converged {converged}/{B}",
                flush=True,
            )
    loads = (load_start, os.getloadavg()[0])
    write_results(args.output, table, methods, sizes, args.points, loads)
    plot(HERE / "refine_time_vs_B.png", table, methods, sizes)
    return 0


def write_results(path, table, methods, sizes, points, loads):
    lines = [
        "## Batched pose refinement (`benchmarks/bench_refine.py`)",
        "",
        f"B cameras x {points} points, float64, noise 1e-3 (normalized units), the same starts for every "
        f"method; {platform.machine()}, {torch.get_num_threads()} torch thread(s), torch {torch.__version__}. "
        "Times are wall-clock seconds, best of 3 for runs under 20 s (one run above), side by side in one "
        "process; the ratio is against this "
        'solver with analytic Jacobians on the same loss (first row of each loss). "cost diff" is the '
        "largest relative difference of any camera's final cost from that row's.",
        "",
        "| method | loss | " + " | ".join(f"B = {B:,}" for B in sizes) + " |",
        "|---|---|" + "---|" * len(sizes),
    ]
    for name, loss, _, _ in methods:
        cells = []
        for B in sizes:
            if (name, loss, B) not in table:
                cells.append("not run")
                continue
            seconds, rel, converged, _, ratio = table[(name, loss, B)]
            cells.append(f"{seconds:.3f} s ({ratio:.1f}x), cost diff {rel:.0e}, {converged}/{B} conv.")
        lines.append(f"| {name} | {loss} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Settings: this solver: function tolerance 1e-6, gradient 1e-10, parameter 1e-8, at most 100 "
        "iterations (Ceres's defaults but the gradient tolerance), Cauchy loss a = 1e-2 on each point's "
        "2-residual block. COLMAP: `gradient_tolerance = 1e-10`, `max_num_iterations = 100`, "
        "`loss_function_scale = 1e-2` (its Cauchy loss, always on), Ceres's default function and parameter "
        "tolerances (pycolmap does not expose them). scipy (no robust loss with 'lm'): `method='lm'`, "
        "`ftol = xtol = gtol = 1e-10`, analytic Jacobian per problem. The autodiff rows run the same solver "
        "with Jacobians from `torch.func.vmap(torch.func.jacrev(...))` / `jacfwd` of the autograd ops.",
        "",
        f"Machine load (1-minute load average; the 2 cores are shared with other jobs): {loads[0]:.1f} at the "
        f"start, {loads[1]:.1f} at the end of this run. Load moves the ratios: compare rows of one run only.",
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
    for name, loss, _, _ in methods:
        Bs = [B for B in sizes if (name, loss, B) in table]
        ax.loglog(Bs, [table[(name, loss, B)][0] for B in Bs], "o-", label=f"{name} ({loss})")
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
