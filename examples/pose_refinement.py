"""Refine 10,000 synthetic camera poses (100 points each) at once, against ground truth.

    python examples/pose_refinement.py [--cameras B] [--points N] [--jacrev-cameras K (100)] [--float32]

Each camera sees its own random points in front of it; observations get Gaussian noise
(1e-3 in normalized image units, about 1 px at f = 1000) and 10% of them are replaced by
gross outliers. Starting poses are ground truth plus noise. ``torch_imgeom.refine.refine_pose``
refines all of them as one batch with the analytic Jacobians and a Huber loss; then the
same solver runs with Jacobians from ``torch.func.vmap(torch.func.jacrev(...))`` on the
first K cameras, for comparison of time and answer.
"""

import argparse
import sys
import time

import torch

import torch_imgeom
from torch_imgeom.refine import levenberg_marquardt, refine_pose

NOISE = 1e-3
OUTLIER_FRACTION = 0.1
HUBER_SCALE = 3e-3  # 3 sigma of the inlier noise, in normalized image units


def make_pose_problems(B, N, noise=NOISE, outlier_fraction=OUTLIER_FRACTION, seed=0, dtype=torch.float64):
    """Ground-truth poses, world points X (B, N, 3), observations x (B, N, 2) and starting poses."""
    g = torch.Generator().manual_seed(seed)
    omega = 0.5 * torch.randn(B, 3, generator=g, dtype=dtype)
    t = torch.randn(B, 3, generator=g, dtype=dtype)
    # Points in the camera frame: a 2 x 2 x 2 box 4 to 6 units in front; then to the world frame.
    in_camera = 2.0 * torch.rand(B, N, 3, generator=g, dtype=dtype) - 1.0
    in_camera[..., 2] += 5.0
    R = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    X = ((in_camera - t[:, None]).unsqueeze(-2) @ R[:, None]).squeeze(-2)  # R^T (P - t)
    x = torch_imgeom.project_points_normalized(omega[:, None], t[:, None], X)
    x = x + noise * torch.randn(x.shape, generator=g, dtype=dtype)
    outliers = torch.rand(B, N, generator=g) < outlier_fraction
    x = torch.where(outliers[..., None], x + 0.2 * (torch.rand(x.shape, generator=g, dtype=dtype) - 0.5), x)
    omega0 = omega + 0.05 * torch.randn(B, 3, generator=g, dtype=dtype)
    t0 = t + 0.1 * torch.randn(B, 3, generator=g, dtype=dtype)
    return {"omega": omega, "t": t, "X": X, "x": x, "omega0": omega0, "t0": t0, "outliers": outliers}


def jacrev_pose_residuals(X, x):
    """The pose residual function of ``refine_pose``, with Jacobians by ``vmap(jacrev)`` of autograd."""

    def one_camera(pose, points, observed):
        projected = torch_imgeom.project_points_normalized(pose[:3], pose[3:], points)
        return (projected - observed).flatten()

    jacobian = torch.func.vmap(torch.func.jacrev(one_camera))
    residual = torch.func.vmap(one_camera)

    def residuals(params, index):
        points, observed = X[index], x[index]
        return residual(params, points, observed), jacobian(params, points, observed)

    return residuals


def refine_with_jacrev(problems, K, **options):
    X, x = problems["X"][:K], problems["x"][:K]
    x0 = torch.cat([problems["omega0"][:K], problems["t0"][:K]], -1)
    return levenberg_marquardt(jacrev_pose_residuals(X, x), x0, residual_block_size=2, indexed=True, **options)


def pose_errors(omega, t, truth):
    """Rotation error (degrees, angle of R_est R_true^T) and translation error per camera."""
    R = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    R_true = torch_imgeom.angle_axis_to_rotation_matrix(truth["omega"][: omega.shape[0]])
    cos = (((R * R_true).sum((-1, -2)) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos)), (t - truth["t"][: t.shape[0]]).norm(dim=-1)


def describe(name, omega, t, truth):
    rot, trans = pose_errors(omega, t, truth)
    print(
        f"  {name:<28} rotation error median {rot.median():.4f} deg (max {rot.max():.3f}), "
        f"translation error median {trans.median():.5f} (max {trans.max():.4f})"
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=10_000)
    parser.add_argument("--points", type=int, default=100)
    parser.add_argument(
        "--jacrev-cameras",
        type=int,
        default=100,
        help="cameras for the jacrev comparison (0 to skip; default %(default)s)",
    )
    parser.add_argument("--float32", action="store_true")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default %(default)s: OpenMP threads slow down badly on a busy machine)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    dtype = torch.float32 if args.float32 else torch.float64
    B, N = args.cameras, args.points
    problems = make_pose_problems(B, N, dtype=dtype)
    print(
        f"synthetic pose refinement: {B} cameras x {N} points, {dtype}, noise {NOISE:g}, "
        f"{int(problems['outliers'].sum())} outliers ({OUTLIER_FRACTION:.0%}), Huber loss scale {HUBER_SCALE:g}, "
        f"backend: {torch_imgeom.backend_report(dtype=dtype)}"
    )
    options = {"loss": "huber", "loss_scale": HUBER_SCALE, "max_iterations": 100}

    start = time.perf_counter()
    result = refine_pose(problems["omega0"], problems["t0"], problems["X"], problems["x"], **options)
    seconds = time.perf_counter() - start
    describe("start:", problems["omega0"], problems["t0"], problems)
    describe("refined (analytic, Huber):", result.omega, result.t, problems)
    print(
        f"  cost {float(result.initial_cost.sum()):.4e} -> {float(result.final_cost.sum()):.4e}, "
        f"iterations median {int(result.iterations.median())} max {int(result.iterations.max())}, "
        f"converged {int(result.converged.sum())}/{B}"
    )
    print(f"  analytic Jacobians: {seconds:.2f} s for {B} cameras ({1e6 * seconds / B:.0f} us per camera)")

    K = min(args.jacrev_cameras, B)
    if K > 0:
        first = [problems[name][:K] for name in ("omega0", "t0", "X", "x")]
        analytic_K = float("inf")
        for _ in range(5):  # the analytic solve of K cameras takes milliseconds: best of 5
            start = time.perf_counter()
            sub = refine_pose(*first, **options)
            analytic_K = min(analytic_K, time.perf_counter() - start)
        start = time.perf_counter()
        reference = refine_with_jacrev(problems, K, **options)
        jacrev_K = time.perf_counter() - start
        difference = (reference.x - sub.x).abs().max()
        print(
            f"  same solver, vmap(jacrev) Jacobians, first {K} cameras: {1e3 * jacrev_K:.1f} ms vs analytic "
            f"{1e3 * analytic_K:.3f} ms ({jacrev_K / analytic_K:.0f}x); largest solution difference {difference:.1e}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
