"""Bundle-adjust a BAL problem: cameras and points together, as Ceres does it.

    python examples/bal_bundle_adjustment.py [FILE] [--solver dense_schur|iterative_schur]
        [--fix-intrinsics] [--fix-first-camera] [--loss huber|cauchy --loss-scale S]
        [--threads N] [--max-iterations N] [--plot OUT.png] [--quiet]

FILE is any BAL file, plain, .bz2 or .gz (default: the Ladybug problem-49-7776-pre shipped in
examples/data/). One line per iteration, in the manner of Ceres's progress output (not with
--quiet), then always exactly

    <STATUS>: <why it stopped> (<n> iterations)
    initial cost: <%.9e>
    final cost: <%.9e>
    time: <seconds of the solve, from loaded problem to result> s

On several processes (points partitioned over the ranks, cameras replicated, one all-reduce of
the camera vector per PCG iteration; gloo on CPU, nccl on GPU), the same result:

    torchrun --standalone --nproc-per-node 2 examples/bal_bundle_adjustment.py FILE --solver iterative_schur

Only rank 0 prints. The exit status is 0 when the solve converged (Ceres's convergence tests),
1 otherwise (MAX_ITERATIONS, TOO_FEW_RESIDUALS, a numerical failure). See docs/bundle_adjustment.md.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

import torch

from torch_imgeom.ba import IterationSummary, bundle_adjust_bal
from torch_imgeom.bal import load_bal

DEFAULT = pathlib.Path(__file__).resolve().parent / "data" / "problem-49-7776-pre.txt"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Bundle adjustment of a BAL problem (Ceres's algorithm).")
    parser.add_argument("file", nargs="?", default=str(DEFAULT), help="BAL file (.txt, .bz2, .gz)")
    parser.add_argument("--solver", choices=["dense_schur", "iterative_schur"], default="dense_schur")
    parser.add_argument("--fix-intrinsics", action="store_true", help="hold f, k1, k2 of every camera constant")
    parser.add_argument("--fix-first-camera", action="store_true", help="hold camera 0 constant (the gauge)")
    parser.add_argument("--loss", choices=["trivial", "huber", "cauchy"], default="trivial")
    parser.add_argument("--loss-scale", type=float, default=1.0, help="the robust loss's scale, pixels")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads of the kernels")
    parser.add_argument("--max-iterations", type=int, default=50)
    parser.add_argument("--plot", metavar="OUT.png", help="before/after: reprojection errors and a top view")
    parser.add_argument("--quiet", action="store_true", help="no per-iteration lines")
    args = parser.parse_args(argv)

    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank = 0
    if distributed:
        import torch.distributed as dist

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        rank = dist.get_rank()
    torch.set_num_threads(args.threads)
    problem = load_bal(args.file)
    talk = rank == 0 and not args.quiet
    if talk:
        print(
            f"{pathlib.Path(args.file).name}: {problem.num_cameras} cameras, {problem.num_points} points, "
            f"{problem.num_observations} observations; {args.solver}"
            + (f", {int(os.environ['WORLD_SIZE'])} processes" if distributed else "")
        )
        print(
            f"{'iter':>4} {'cost':>14} {'cost_change':>12} {'|gradient|':>10} {'|step|':>10} "
            f"{'tr_ratio':>9} {'tr_radius':>9} {'ls_iter':>7} {'time':>8}"
        )

    def progress(it: IterationSummary) -> None:
        if talk:
            print(
                f"{it.iteration:4d} {it.cost:14.6e} {it.cost_change:12.2e} {it.gradient_max_norm:10.2e} "
                f"{it.step_norm:10.2e} {it.relative_decrease:9.2e} {it.trust_region_radius:9.2e} "
                f"{it.linear_solver_iterations:7d} {it.time:8.2e}",
                flush=True,
            )

    result = bundle_adjust_bal(
        problem,
        solver=args.solver,
        fix_intrinsics=args.fix_intrinsics,
        fixed_cameras=[0] if args.fix_first_camera else None,
        loss=args.loss,
        loss_scale=args.loss_scale,
        distributed=distributed,
        callback=progress,
        max_iterations=args.max_iterations,
    )
    if rank == 0:
        # Always, --quiet or not: a stop that is not convergence must never pass for a result.
        print(f"{result.status_name}: {result.message} ({result.iterations} iterations)")
        print(f"initial cost: {result.initial_cost:.9e}")
        print(f"final cost: {result.final_cost:.9e}")
        print(f"time: {result.time:.6f} s")
        if args.plot:
            plot(problem, result, args.plot)
    if distributed:
        import torch.distributed as dist

        dist.destroy_process_group()
    return 0 if result.converged else 1


def plot(problem: object, result: object, path: str) -> None:
    """Reprojection-error histograms before and after, and a top view of the points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torch_imgeom.bal import bal_project

    def errors(cameras: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        predicted = bal_project(cameras[problem.camera_index], points[problem.point_index])  # type: ignore[attr-defined]
        return torch.linalg.vector_norm(predicted - problem.observations, dim=-1)  # type: ignore[attr-defined]

    before = errors(problem.cameras, problem.points)  # type: ignore[attr-defined]
    after = errors(result.cameras, result.points)  # type: ignore[attr-defined]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    top = float(torch.quantile(before, 0.99))
    bins = torch.linspace(0, top, 60).tolist()
    ax1.hist(before.clamp(max=top).tolist(), bins=bins, alpha=0.6, label=f"before (median {before.median():.2f} px)")
    ax1.hist(after.clamp(max=top).tolist(), bins=bins, alpha=0.6, label=f"after (median {after.median():.2f} px)")
    ax1.set_xlabel("reprojection error (pixels)")
    ax1.set_ylabel("observations")
    ax1.set_yscale("log")
    ax1.legend()
    for pts, label in ((problem.points, "before"), (result.points, "after")):  # type: ignore[attr-defined]
        keep = pts.norm(dim=-1) < float(torch.quantile(pts.norm(dim=-1), 0.98))
        ax2.scatter(pts[keep, 0].tolist(), pts[keep, 2].tolist(), s=0.3, alpha=0.5, label=label)
    ax2.set_xlabel("x")
    ax2.set_ylabel("z")
    ax2.set_title("points, top view")
    ax2.legend(markerscale=10)
    fig.suptitle(f"bundle adjustment: cost {result.initial_cost:.4g} -> {result.final_cost:.4g}")  # type: ignore[attr-defined]
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
