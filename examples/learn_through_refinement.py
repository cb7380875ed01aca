"""Train a network end to end through ``refine_pose``: per-point confidence weights.

Synthetic data: B cameras, N points each, a third of the observations outliers. Every point has
a 2-vector of features that hints (noisily) at whether it is an outlier; a small network maps
features to a weight in (0, 1), ``refine_pose`` solves the weighted least-squares pose from a
perturbed start, and the loss is the refined pose's error against the truth. The gradient of
that loss reaches the network only through the solver: by the implicit function theorem with
the full Hessian (``backward="implicit"``), with ``J^T J`` in its place (``"gauss_newton"``,
theseus's choice), or not at all (``"none"``: the network never learns).

    python examples/learn_through_refinement.py [--epochs 40] [--plot learn_through_refinement.png]
"""

from __future__ import annotations

import argparse
import time

import torch

import torch_imgeom
from torch_imgeom.refine import refine_pose

F64 = torch.float64


def make_data(B: int, N: int, outliers: float, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    omega = 0.3 * torch.randn(B, 3, generator=g, dtype=F64)
    t = 0.3 * torch.randn(B, 3, generator=g, dtype=F64)
    cam = torch.randn(B, N, 3, generator=g, dtype=F64) * torch.tensor([1.0, 1.0, 0.5], dtype=F64)
    cam[..., 2] += 5.0
    R = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    X = ((cam - t[:, None]).unsqueeze(-2) @ R[:, None]).squeeze(-2)
    x = cam[..., :2] / cam[..., 2:] + 1e-3 * torch.randn(B, N, 2, generator=g, dtype=F64)
    bad = torch.rand(B, N, generator=g) < outliers
    x = torch.where(bad[..., None], x + 0.1 * torch.randn(B, N, 2, generator=g, dtype=F64), x)
    # Features: the first says "outlier" through noise, the second is noise.
    features = torch.randn(B, N, 2, generator=g, dtype=F64)
    features[..., 0] += torch.where(bad, 2.0, -2.0)
    start = torch.cat([omega + 0.05 * torch.randn(B, 3, generator=g, dtype=F64), t + 0.05], -1)
    return {"omega": omega, "t": t, "X": X, "x": x, "features": features, "start": start, "bad": bad}


def pose_error(result: torch.Tensor, data: dict[str, torch.Tensor]) -> torch.Tensor:
    return ((result[:, :3] - data["omega"]).square().sum(-1) + (result[:, 3:] - data["t"]).square().sum(-1)).mean()


def train(mode: str, data: dict[str, torch.Tensor], test: dict[str, torch.Tensor], epochs: int) -> list[float]:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)).to(F64)
    optimizer = torch.optim.Adam(net.parameters(), lr=0.05)
    errors = []
    for epoch in range(epochs + 1):
        with torch.no_grad():  # held-out problems, no gradient
            w = torch.sigmoid(net(test["features"])).squeeze(-1)
            r = refine_pose(test["start"][:, :3], test["start"][:, 3:], test["X"], test["x"], weights=w)
            errors.append(float(pose_error(r.x, test)))
        if epoch == epochs:
            break
        weights = torch.sigmoid(net(data["features"])).squeeze(-1)
        result = refine_pose(
            data["start"][:, :3], data["start"][:, 3:], data["X"], data["x"], weights=weights, backward=mode
        )
        loss = pose_error(result.x, data)
        optimizer.zero_grad()
        if loss.requires_grad:  # backward="none": the solver gives the network nothing
            loss.backward()
            optimizer.step()
    return errors


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--cameras", type=int, default=64)
    parser.add_argument("--points", type=int, default=40)
    parser.add_argument("--plot", default=None, help="write the curves to this PNG")
    args = parser.parse_args(argv)
    data = make_data(args.cameras, args.points, 1 / 3, seed=0)
    test = make_data(args.cameras, args.points, 1 / 3, seed=1)
    uniform = refine_pose(test["start"][:, :3], test["start"][:, 3:], test["X"], test["x"]).x
    oracle = refine_pose(
        test["start"][:, :3], test["start"][:, 3:], test["X"], test["x"], weights=(~test["bad"]).to(F64)
    ).x
    print(
        f"held-out pose error: uniform weights {float(pose_error(uniform, test)):.3e}, "
        f"oracle (outliers dropped) {float(pose_error(oracle, test)):.3e}"
    )
    curves = {}
    for mode in ("implicit", "gauss_newton", "none"):
        start = time.perf_counter()
        curves[mode] = train(mode, data, test, args.epochs)
        print(
            f"{mode:>12}: "
            + " ".join(f"{e:.2e}" for e in curves[mode][:: max(1, args.epochs // 8)])
            + f"  (final {curves[mode][-1]:.3e}, {time.perf_counter() - start:.1f} s)"
        )
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for mode, errors in curves.items():
            ax.semilogy(errors, label=f'backward="{mode}"')
        ax.axhline(float(pose_error(oracle, test)), color="gray", linestyle=":", label="oracle weights")
        ax.set_xlabel("epoch")
        ax.set_ylabel("held-out pose error")
        ax.set_title("Learning confidence weights through refine_pose")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
