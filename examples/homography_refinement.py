"""Refine synthetic homographies from noisy correspondences, starting from the normalized DLT.

    python examples/homography_refinement.py [--homographies B] [--points N]

Each homography maps random points of a 640 x 480 image (coordinates in pixels) to a
second view with 0.5 px Gaussian noise. ``torch_imgeom.refine.homography_dlt`` gives the
linear estimate; ``refine_homography`` then minimizes the transfer error with H on the unit
sphere (seed section 2: 8 parameters, wrapped by eq. 4 after every step), all B at once.
"""

import argparse
import sys
import time

import torch

import torch_imgeom
from torch_imgeom.refine import homography_dlt, refine_homography

NOISE_PX = 0.5


def make_homography_problems(B, N, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([640.0, 480.0], dtype=dtype)
    # A random plane seen from two cameras is a random perturbation of a similarity here.
    H = torch.eye(3, dtype=dtype) + 0.1 * torch.randn(B, 3, 3, generator=g, dtype=dtype)
    H[:, :2, 2] = 50.0 * torch.randn(B, 2, generator=g, dtype=dtype)
    H[:, 2, :2] = 2e-4 * torch.randn(B, 2, generator=g, dtype=dtype)
    x1 = torch.rand(B, N, 2, generator=g, dtype=dtype) * size
    ones = torch.ones(B, N, 1, dtype=dtype)
    clean = torch_imgeom.apply_homography(H[:, None], torch.cat([x1, ones], -1))
    x2 = clean + NOISE_PX * torch.randn(clean.shape, generator=g, dtype=dtype)
    return H, x1, x2, clean


def transfer_rms(H, x1, target):
    mapped = torch_imgeom.apply_homography(H[:, None], torch.cat([x1, torch.ones_like(x1[..., :1])], -1))
    return ((mapped - target) ** 2).sum(-1).mean(-1).sqrt()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--homographies", type=int, default=2_000)
    parser.add_argument("--points", type=int, default=50)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default %(default)s: OpenMP threads slow down badly on a busy machine)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    B, N = args.homographies, args.points
    H, x1, x2, clean = make_homography_problems(B, N)
    print(f"homography refinement: {B} homographies x {N} correspondences, noise {NOISE_PX} px, float64")

    start = time.perf_counter()
    H_dlt = homography_dlt(x1, x2)
    dlt_seconds = time.perf_counter() - start
    start = time.perf_counter()
    result = refine_homography(H_dlt, x1, x2, function_tolerance=1e-10, parameter_tolerance=1e-12)
    seconds = time.perf_counter() - start

    for name, estimate in (("normalized DLT", H_dlt), ("refined", result.H)):
        to_observed = transfer_rms(estimate, x1, x2)
        to_truth = transfer_rms(estimate, x1, clean)
        print(
            f"  {name:<15} transfer RMS to the noisy points {to_observed.mean():.4f} px, "
            f"to the noise-free points {to_truth.mean():.4f} px (mean over homographies)"
        )
    print(f"  ground truth    transfer RMS to the noisy points {transfer_rms(H, x1, x2).mean():.4f} px")
    print(
        f"  cost {float(result.initial_cost.sum()):.6e} -> {float(result.final_cost.sum()):.6e}, iterations median "
        f"{int(result.iterations.median())}, converged {int(result.converged.sum())}/{B}, "
        f"parameters within the ball |v| <= pi: {bool((result.x.norm(dim=-1) <= torch.pi + 1e-12).all())}"
    )
    print(f"  time: DLT {dlt_seconds:.2f} s, refinement {seconds:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
