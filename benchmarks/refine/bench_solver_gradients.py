"""Gradients through pose refinement, side by side: torch_imgeom's backward modes against theseus's.

B noisy pose problems (N points each, float64, 1 thread). The quantity differentiated is
``L = sum(v_R * R*) + sum(v_t * t*)`` of the refined pose (rotation matrix and translation: the
same in both libraries' parameterizations), with respect to the observations ``x (B, N, 2)``.
The reference is torch_imgeom's implicit gradient at tight tolerances (the tests check it
against central differences of Newton-polished solutions to 1e-6, measured 1e-9). Each method
runs at its own default tolerances (ours: Ceres's; theseus: its defaults, 50 iterations); the
error is per problem, ``|g - g_ref| / |g_ref|``, reported as median and max.

    python benchmarks/refine/bench_solver_gradients.py [--batch 256] [--points 25]
        [--speed-batch 10000] [--speed-points 100] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import pathlib
import sys
import time

import torch
from bench_refine import _theseus_classes

import torch_imgeom
from torch_imgeom.refine import refine_pose

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # benchmarks/: harness.py, targets.py
from harness import best

F64 = torch.float64
TIGHT = {"function_tolerance": 1e-300, "gradient_tolerance": 1e-14, "parameter_tolerance": 1e-14, "max_iterations": 100}
LOSSES = {"trivial": None, "huber": 3e-3}


def problems(B: int, N: int, seed: int = 0, spread: float = 1.0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    omega = 0.3 * torch.randn(B, 3, generator=g, dtype=F64)
    t = 0.5 * torch.randn(B, 3, generator=g, dtype=F64)
    cam = torch.randn(B, N, 3, generator=g, dtype=F64) * torch.tensor([1.0, 1.0, 0.5], dtype=F64)
    cam[..., 2] += 5.0
    R = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    X = ((cam - t[:, None]).unsqueeze(-2) @ R[:, None]).squeeze(-2)
    x = cam[..., :2] / cam[..., 2:] + 2e-3 * torch.randn(B, N, 2, generator=g, dtype=F64)
    outliers = torch.rand(B, N, generator=g) < 0.1
    x = torch.where(outliers[..., None], x + 0.03 * torch.randn(B, N, 2, generator=g, dtype=F64), x)
    return {
        "X": X,
        "x": x,
        "omega0": omega + spread * 0.03 * torch.randn(B, 3, generator=g, dtype=F64),
        "t0": t + spread * 0.05 * torch.randn(B, 3, generator=g, dtype=F64),
        "v_R": torch.randn(B, 3, 3, generator=g, dtype=F64),
        "v_t": torch.randn(B, 3, generator=g, dtype=F64),
    }


def objective(p: dict[str, torch.Tensor], R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return (p["v_R"] * R).sum() + (p["v_t"] * t).sum()


def ours(
    p: dict[str, torch.Tensor], loss: str, mode: str, **options: float
) -> tuple[torch.Tensor, float, float, torch.Tensor | None]:
    x = p["x"].clone().requires_grad_(True)
    kwargs = {} if LOSSES[loss] is None else {"loss": loss, "loss_scale": LOSSES[loss]}
    start = time.perf_counter()
    result = refine_pose(p["omega0"], p["t0"], p["X"], x, backward=mode, **kwargs, **options)
    forward = time.perf_counter() - start
    L = objective(p, torch_imgeom.angle_axis_to_rotation_matrix(result.omega), result.t)
    (grad,) = torch.autograd.grad(L, x)
    return grad, forward, time.perf_counter() - start, result.gradient_exact


def theseus_method(th, loss: str, mode: str):
    backward_mode = {
        "IMPLICIT": th.BackwardMode.IMPLICIT,
        "UNROLL": th.BackwardMode.UNROLL,
        "TRUNCATED": th.BackwardMode.TRUNCATED,
        "DLM": th.BackwardMode.DLM,
    }[mode]

    class Huber(th.RobustLoss):
        """Ceres's Huber on the squared norm s, radius = a^2."""

        @staticmethod
        def _evaluate_impl(s, radius):
            return torch.where(s <= radius, s, 2.0 * torch.sqrt(s * radius) - radius)

        @staticmethod
        def _linearize_impl(s, radius):
            return torch.where(s <= radius, torch.ones_like(s), torch.sqrt(radius / s))

    # theseus's normalized reprojection cost, as benchmarks/refine/bench_refine.py builds it (Jacobians by hand).
    Reprojection = _theseus_classes(th)[1]

    def run(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, float, float]:
        N = p["X"].shape[1]
        x = p["x"].clone().requires_grad_(True)
        start = time.perf_counter()
        pose = th.SE3(tensor=torch.cat([th.SO3.exp_map(p["omega0"]).tensor, p["t0"].unsqueeze(-1)], -1), name="pose")
        objective_ = th.Objective(dtype=F64)
        log_radius = th.Variable(torch.full((1, 1), math.log((LOSSES[loss] or 1.0) ** 2), dtype=F64), name="lr")
        for i in range(N):
            cost = Reprojection(
                pose,
                th.Point3(tensor=p["X"][:, i].contiguous(), name=f"X{i}"),
                th.Point2(tensor=x[:, i], name=f"x{i}"),
                name=f"r{i}",
            )
            objective_.add(
                cost if LOSSES[loss] is None else th.RobustCostFunction(cost, Huber, log_radius, name=f"h{i}")
            )
        optimizer = th.LevenbergMarquardt(
            objective_, linear_solver_cls=th.CholeskyDenseSolver, vectorize=True, max_iterations=50
        )
        layer = th.TheseusLayer(optimizer)
        inputs = {"pose": pose.tensor, **{f"x{i}": x[:, i] for i in range(N)}}
        kwargs = {"backward_mode": backward_mode, "damping": 1e-3, "adaptive_damping": True}
        if mode == "TRUNCATED":
            kwargs["backward_num_iterations"] = 5
        solution, _ = layer.forward(inputs, optimizer_kwargs=kwargs)
        forward = time.perf_counter() - start
        T = solution["pose"]
        (grad,) = torch.autograd.grad(objective(p, T[:, :, :3], T[:, :, 3]), x)
        return grad, forward, time.perf_counter() - start, None

    return run


def speed_rows(B: int, N: int) -> list[str]:
    """refine_pose's backward against its forward solve at scale (the backend's choice: C++ on
    CPU): the solve alone, the forward when a gradient is wanted (the solve, then the Newton
    polish: two closed-form Hessians and 6x6 factorizations), and the backward (one 6x6 solve and
    one pass over the points per camera). Best of 5 runs (a shared machine's noise only adds)."""
    rows = []
    for spread in (1.0, 8.0):
        p = problems(B, N, seed=1, spread=spread)
        for loss in LOSSES:
            kwargs = {} if LOSSES[loss] is None else {"loss": loss, "loss_scale": LOSSES[loss]}
            iterations = refine_pose(p["omega0"], p["t0"], p["X"], p["x"], **kwargs).iterations.double().mean()

            def solve(p=p, kwargs=kwargs) -> None:
                refine_pose(p["omega0"], p["t0"], p["X"], p["x"], **kwargs)

            forwards, backwards = [], []
            for _ in range(5):
                x = p["x"].clone().requires_grad_(True)
                start = time.perf_counter()
                result = refine_pose(p["omega0"], p["t0"], p["X"], x, **kwargs)
                forwards.append(time.perf_counter() - start)
                quantity = objective(p, torch_imgeom.angle_axis_to_rotation_matrix(result.omega), result.t)
                start = time.perf_counter()
                torch.autograd.grad(quantity, x)
                backwards.append(time.perf_counter() - start)
            solve_time, forward, backward = best(solve, warm=False), min(forwards), min(backwards)
            rows.append(
                f"| {loss} | {spread:g} | {float(iterations):.1f} | {solve_time:.3f} | {forward:.3f} | "
                f"{backward:.3f} | {backward / solve_time:.2f} | {forward / solve_time:.2f} |"
            )
            print(rows[-1], flush=True)
    return [
        "",
        f"## Speed at scale: B = {B}, N = {N}, 1 thread",
        "",
        f"`--speed-batch {B} --speed-points {N}`: the backend's choice (C++ on the CPU: the solve, "
        "`refine_pose_hessian` and `refine_pose_pullback`, csrc/refine_kernels.cpp). Start = the pose's "
        "perturbation (x 0.03 rad, 0.05). Seconds, best of 5: the solve without gradient; the forward "
        "with one (the solve, then one Newton polish with the full Hessian at both points); the backward "
        "(the gradient in the observations). The backward reads every point once and writes its "
        "gradient (48 bytes): at ~3 LM iterations (4 passes over the points) it cannot reach 0.1x.",
        "",
        "| loss | start | iterations | solve s | forward with gradient s | backward s | backward / solve | "
        "forward / solve |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--points", type=int, default=25)
    parser.add_argument("--speed-batch", type=int, default=10000, help="0: no speed section")
    parser.add_argument("--speed-points", type=int, default=100)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).with_name("results_solver_gradients.md")))
    parser.add_argument("--quick", action="store_true", help="--batch 64 --speed-batch 1000")
    args = parser.parse_args(argv)
    if args.quick:
        args.batch, args.speed_batch = 64, 1000
    torch.set_num_threads(1)
    p = problems(args.batch, args.points)
    rows = []
    methods: list[tuple[str, object]] = []
    for mode in ("implicit", "gauss_newton", "unroll"):
        methods.append((f"torch_imgeom {mode}", lambda p, loss, mode=mode: ours(p, loss, mode)))
    try:
        import theseus as th

        version = importlib.metadata.version("theseus-ai")
        for mode in ("IMPLICIT", "UNROLL", "TRUNCATED", "DLM"):
            methods.append((f"theseus {version} {mode}", lambda p, loss, mode=mode: theseus_method(th, loss, mode)(p)))
    except Exception as error:  # theseus's import pulls optional native pieces
        rows.append(f"| theseus not available: {type(error).__name__}: {error} | | | | | | |")
    for loss in LOSSES:
        reference = ours(p, loss, "implicit", **TIGHT)[0]
        ref_norm = reference.flatten(1).norm(dim=-1)
        for name, run in methods:
            ours(p, loss, "implicit")  # warm-up (first-call costs)
            grad, forward, total, exact = run(p, loss)
            error = (grad - reference).flatten(1).norm(dim=-1) / ref_norm
            flagged = "" if exact is None else f"{int(exact.sum())}/{len(exact)}"
            if exact is not None and bool(exact.any()):
                flagged += f" (max {float(error[exact].max()):.1e})"
            rows.append(
                f"| {name} | {loss} | {float(error.median()):.1e} | {float(error.max()):.1e} | {flagged} | "
                f"{forward:.3f} | {total - forward:.3f} |"
            )
            print(rows[-1], flush=True)
    header = [
        "# Gradients through pose refinement: torch_imgeom vs theseus",
        "",
        f"`python benchmarks/refine/bench_solver_gradients.py --batch {args.batch} --points {args.points}`: "
        f"B = {args.batch} noisy pose problems (10 % outliers), N = {args.points}, float64, 1 thread, torch "
        f"{torch.__version__}. Gradient of `sum(v_R * R) + sum(v_t * t)` of the refined pose with respect to the "
        "observations; error per problem against torch_imgeom's implicit gradient at tight tolerances (itself "
        "equal to finite differences of Newton-polished solutions, tests/test_differentiable_solvers.py). Each "
        "method at its default tolerances. Times in seconds: forward (the solve, with whatever the backward "
        "mode needs), backward (autograd.grad of the quantity). A shared 2-core machine: compare within a run. "
        "`gradient_exact`: the problems torch_imgeom reports exact, and the largest error among them.",
        "",
        "| method | loss | error median | error max | `gradient_exact` (their max error) | forward s | backward s |",
        "|---|---|---|---|---|---|---|",
    ]
    if args.speed_batch:
        rows += speed_rows(args.speed_batch, args.speed_points)
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text("\n".join(header + rows) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
