"""Refine every camera pose of a BAL problem at once, with points and intrinsics fixed.

    python examples/bal_pose_refinement.py [FILE] [--float32]

FILE is any BAL file (default: the Ladybug problem-49-7776-pre shipped in examples/data/).
Each camera is its own 6-parameter least-squares problem (its observations padded to one
length and masked), and all of them are solved as one batch by
``torch_imgeom.refine.levenberg_marquardt`` with the analytic Jacobians of
``torch_imgeom.bal.bal_project_jacobians``. On problem-49-7776-pre, float64, the final cost
is Ceres 2.2.0's converged poses-only cost 1.899117890e+05 (see examples/data/README.md).
"""

import argparse
import pathlib
import sys
import time

import torch

from torch_imgeom.bal import bal_project_jacobians, load_bal, pose_batch
from torch_imgeom.refine import levenberg_marquardt

DEFAULT = pathlib.Path(__file__).resolve().parent / "data" / "problem-49-7776-pre.txt"
# Tighter than Ceres's defaults (1e-6, 1e-10, 1e-8) so that every camera converges fully.
# Ceres 2.2.0's converged poses-only costs (examples/data/README.md).
CERES_POSES_ONLY = {
    "problem-49-7776-pre.txt": 1.899117890e05,
    "bal-ladybug-problem-49-7776-pre-shrink-1800.txt": 2.736155787e04,
    "dubrovnik-3-7-pre.txt": 1.313703322e02,
}
TOLERANCES = {"function_tolerance": 1e-14, "gradient_tolerance": 1e-10, "parameter_tolerance": 1e-14}


def refine_bal_poses(path, dtype=torch.float64, max_iterations=100):
    """Load ``path`` and refine all camera poses; returns (problem, batch, result, seconds)."""
    problem = load_bal(path, dtype=dtype)
    batch = pose_batch(problem)
    intrinsics = batch.intrinsics

    def residuals(pose, index):
        camera = torch.cat([pose, intrinsics[index]], dim=-1)
        predicted, J_w, J_t = bal_project_jacobians(camera[:, None], batch.points[index])
        r = predicted - batch.observations[index]
        return r.flatten(1), torch.cat([J_w, J_t], dim=-1).flatten(1, 2)

    start = time.perf_counter()
    result = levenberg_marquardt(
        residuals,
        problem.cameras[:, :6].clone(),
        mask=batch.mask.repeat_interleave(2, dim=-1),
        residual_block_size=2,
        indexed=True,
        max_iterations=max_iterations,
        **TOLERANCES,
    )
    return problem, batch, result, time.perf_counter() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", nargs="?", default=str(DEFAULT), help="a BAL file (default: %(default)s)")
    parser.add_argument("--float32", action="store_true", help="solve in float32 instead of float64")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default %(default)s: OpenMP threads slow down badly on a busy machine)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    dtype = torch.float32 if args.float32 else torch.float64
    problem, _, result, seconds = refine_bal_poses(args.file, dtype=dtype)
    initial, final = float(result.initial_cost.sum()), float(result.final_cost.sum())
    n_obs = problem.num_observations
    print(
        f"BAL pose refinement: {pathlib.Path(args.file).name}, {problem.num_cameras} cameras as one batch, "
        f"{problem.num_points} points and intrinsics fixed, {n_obs} observations, {dtype}"
    )
    print(f"initial cost: {initial:.9e}")
    print(f"final cost: {final:.9e}")
    reference = CERES_POSES_ONLY.get(pathlib.Path(args.file).name)
    if reference is not None:
        print(f"Ceres 2.2.0 poses-only cost: {reference:.9e} (relative difference {final / reference - 1:+.1e})")
    print(f"RMS reprojection error: {(2 * initial / n_obs) ** 0.5:.3f} px -> {(2 * final / n_obs) ** 0.5:.3f} px")
    its = result.iterations
    print(f"iterations per camera: min {int(its.min())}, median {int(its.median())}, max {int(its.max())}")
    statuses = {}
    for name in result.status_names():
        statuses[name] = statuses.get(name, 0) + 1
    print("status: " + ", ".join(f"{k} x{v}" for k, v in sorted(statuses.items())))
    print(f"time: {seconds:.3f} s")
    return 0 if bool(result.converged.all()) else 1


if __name__ == "__main__":
    sys.exit(main())
