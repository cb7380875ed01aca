"""Bundle-adjust a COLMAP reconstruction, as pycolmap's ``bundle_adjustment`` does.

    python examples/colmap_bundle_adjustment.py [MODEL_DIR] [--perturb SIGMA] [--out DIR]
        [--plot OUT.png] [--refine-principal-point] [--loss huber|cauchy --loss-scale S]
        [--solver auto|dense_schur|iterative_schur] [--threads N] [--quiet]

MODEL_DIR is a COLMAP sparse model (cameras, images, points3D as .bin or .txt; COLMAP 4's rigs
and frames kept). Without it, the small synthetic model shipped in examples/data/colmap-synthetic
(pycolmap 4.2.1's synthesize_dataset: 2 SIMPLE_RADIAL cameras, 20 images, 300 points, noisy
poses, points and keypoints). ``--perturb SIGMA`` adds Gaussian noise of SIGMA times the scene's
radius to every 3D point before adjusting. One line per iteration (Ceres's progress columns,
unless --quiet), then always

    <STATUS>: <why it stopped> (<n> iterations)
    initial cost: <%.9e>
    final cost: <%.9e>
    mean reprojection error: <before> -> <after> px
    time: <seconds> s

The cost is 0.5 * sum |r|^2 in pixels (Ceres's, pycolmap's summary.final_cost). ``--out DIR``
writes the adjusted model (binary); ``--plot`` the reprojection-error histograms before and after.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch

from torch_imgeom import colmap
from torch_imgeom.ba import IterationSummary

DEFAULT = pathlib.Path(__file__).resolve().parent / "data" / "colmap-synthetic"


def perturb(rec: colmap.Reconstruction, sigma: float, seed: int = 0) -> colmap.Reconstruction:
    """A copy whose 3D points moved by Gaussian noise of ``sigma`` times the scene's radius."""
    g = torch.Generator().manual_seed(seed)
    center = rec.points3D.median(0).values
    radius = float(torch.linalg.vector_norm(rec.points3D - center, dim=-1).median())
    moved = rec.points3D + sigma * radius * torch.randn(rec.points3D.shape, generator=g, dtype=rec.points3D.dtype)
    out = colmap.Reconstruction(**{**rec.__dict__, "points3D": moved})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Bundle adjustment of a COLMAP model (pycolmap's options).")
    parser.add_argument("model", nargs="?", default=str(DEFAULT), help="COLMAP sparse model folder")
    parser.add_argument("--perturb", type=float, default=0.0, metavar="SIGMA", help="noise on the points (x radius)")
    parser.add_argument("--out", metavar="DIR", help="write the adjusted model here (binary)")
    parser.add_argument("--plot", metavar="OUT.png", help="reprojection-error histograms before and after")
    parser.add_argument("--refine-principal-point", action="store_true")
    parser.add_argument("--loss", choices=["trivial", "huber", "cauchy"], default="trivial")
    parser.add_argument("--loss-scale", type=float, default=1.0, help="the robust loss's scale, pixels")
    parser.add_argument("--solver", choices=["auto", "dense_schur", "iterative_schur"], default="auto")
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1, help="CPU threads of the kernels")
    parser.add_argument("--quiet", action="store_true", help="no per-iteration lines")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    rec = colmap.read_model(args.model)
    if args.perturb:
        rec = perturb(rec, args.perturb)
    models = sorted({c.model for c in rec.cameras.values()})
    print(
        f"{pathlib.Path(args.model).name}: {len(rec.cameras)} camera(s) {', '.join(models)}, "
        f"{rec.image_ids.numel()} images, {rec.point3D_ids.numel()} points, {rec.num_observations} observations"
    )
    if not args.quiet:
        print(
            f"{'iter':>4} {'cost':>14} {'cost_change':>12} {'|gradient|':>10} {'|step|':>10} "
            f"{'tr_ratio':>9} {'tr_radius':>9} {'ls_iter':>7} {'time':>8}"
        )

    def progress(it: IterationSummary) -> None:
        if not args.quiet:
            print(
                f"{it.iteration:4d} {it.cost:14.6e} {it.cost_change:12.2e} {it.gradient_max_norm:10.2e} "
                f"{it.step_norm:10.2e} {it.relative_decrease:9.2e} {it.trust_region_radius:9.2e} "
                f"{it.linear_solver_iterations:7d} {it.time:8.2e}",
                flush=True,
            )

    before = torch.linalg.vector_norm(rec.reprojection_residuals(), dim=-1)
    result = colmap.bundle_adjust(
        rec,
        refine_principal_point=args.refine_principal_point,
        loss=args.loss,
        loss_scale=args.loss_scale,
        solver=args.solver,
        callback=progress,
        max_iterations=args.max_iterations,
    )
    after = torch.linalg.vector_norm(result.reconstruction.reprojection_residuals(), dim=-1)
    print(f"{result.status_name}: {result.message} ({result.iterations} iterations, {result.solver})")
    print(f"initial cost: {result.initial_cost:.9e}")
    print(f"final cost: {result.final_cost:.9e}")
    print(f"mean reprojection error: {float(before.mean()):.4f} -> {float(after.mean()):.4f} px")
    print(f"time: {result.time:.6f} s")
    if args.out:
        pathlib.Path(args.out).mkdir(parents=True, exist_ok=True)
        colmap.write_model(result.reconstruction, args.out)
        print(f"wrote {args.out}")
    if args.plot:
        plot(before, after, result, args.plot)
    return 0 if result.converged else 1


def plot(before: torch.Tensor, after: torch.Tensor, result: colmap.BundleAdjustmentResult, path: str) -> None:
    """Reprojection-error histograms before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    top = float(torch.quantile(before, 0.99))
    bins = torch.linspace(0, top, 60).tolist()
    ax.hist(before.clamp(max=top).tolist(), bins=bins, alpha=0.6, label=f"before (median {before.median():.2f} px)")
    ax.hist(after.clamp(max=top).tolist(), bins=bins, alpha=0.6, label=f"after (median {after.median():.2f} px)")
    ax.set_xlabel("reprojection error (pixels)")
    ax.set_ylabel("observations")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(f"COLMAP bundle adjustment: cost {result.initial_cost:.4g} -> {result.final_cost:.4g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
