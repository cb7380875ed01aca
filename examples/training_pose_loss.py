"""Train a small network with a reprojection loss through torch_imgeom's ops, by autograd.

    python examples/training_pose_loss.py [--steps S]

A fixed 3D object (12 points) is seen by random cameras. A 3-layer MLP reads the 12
observed image points (24 numbers) and predicts the pose ``(omega, t)``; the loss is the
mean squared reprojection error ``|project_points_normalized(omega, t, X) - x|^2``, so its
gradient flows through the ops' analytic backward (no pose labels are used). Prints the
loss curve, which falls by orders of magnitude.
"""

import argparse
import sys
import time

import torch

import torch_imgeom

N_POINTS = 12


def random_poses(batch, generator):
    omega = 0.4 * torch.randn(batch, 3, generator=generator)
    depth = 6.0 + (torch.rand(batch, 1, generator=generator) - 0.5)
    t = torch.cat([0.5 * torch.randn(batch, 2, generator=generator), depth], -1)
    return omega, t


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default %(default)s: OpenMP threads slow down badly on a busy machine)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    obj = 0.7 * torch.randn(N_POINTS, 3, generator=g)  # the object, in its own (world) frame
    net = torch.nn.Sequential(
        torch.nn.Linear(2 * N_POINTS, 128),
        torch.nn.ReLU(),
        torch.nn.Linear(128, 128),
        torch.nn.ReLU(),
        torch.nn.Linear(128, 6),
    )
    with torch.no_grad():  # start near "no rotation, object ~5.6 units ahead"
        net[-1].weight.mul_(0.01)
        net[-1].bias.zero_()
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, args.steps)
    print(f"training an MLP (24 -> 128 -> 128 -> 6) with a reprojection loss, {args.steps} steps of {args.batch}")
    start = time.perf_counter()
    losses = []
    for step in range(args.steps + 1):
        omega, t = random_poses(args.batch, g)
        observed = torch_imgeom.project_points_normalized(omega[:, None], t[:, None], obj)
        raw = net(observed.flatten(1))
        # Depth 3 + softplus keeps the predicted camera in front of the object.
        pose = torch.cat([raw[:, :5], 3.0 + torch.nn.functional.softplus(raw[:, 5:] + 2.5)], -1)
        predicted = torch_imgeom.project_points_normalized(pose[:, None, :3], pose[:, None, 3:], obj)
        loss = ((predicted - observed) ** 2).sum(-1).mean()
        if step < args.steps:
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
        losses.append(float(loss.detach()))
        if step % (args.steps // 10) == 0:
            with torch.no_grad():
                rotation_error = torch.rad2deg((pose[:, :3] - omega).norm(dim=-1)).median()
            print(f"  step {step:4d}  loss {losses[-1]:.3e}  median |omega_pred - omega| {rotation_error:.2f} deg")
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    print(
        f"loss (mean of 20 steps): {first:.3e} at the start -> {last:.3e} at the end ({first / last:.0f}x lower), "
        f"{time.perf_counter() - start:.1f} s"
    )
    return 0 if last < first / 10 else 1


if __name__ == "__main__":
    sys.exit(main())
