"""Where the time of the explicit-Jacobian kernels goes (see benchmarks/ops/profile.md).

Run under a native sampling profiler, e.g.
    py-spy record --native --rate 200 --format raw -o prof.raw -- .venv/bin/python benchmarks/ops/profile_jacobians.py
It also times filling a freshly allocated buffer against refilling one in use: the cost of
first-touch page faults, which bounds any kernel that writes a new output of that size.
"""

import argparse
import time

import torch

from torch_imgeom import jacobians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000, help="rows per call (default %(default)s)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    N = args.n
    P = torch.randn(3, 4)
    X = torch.randn(N, 4)
    om = torch.randn(N, 3)
    v = torch.randn(N, 3)
    for f, inputs in [(jacobians.project_points, (P, X)), (jacobians.rotate_angle_axis, (om, v))]:
        f(*inputs)
        t = time.perf_counter()
        for _ in range(15):
            f(*inputs)
        print(f.__name__, (time.perf_counter() - t) / 15 * 1e3, "ms")
    buf = torch.empty(N * 32)
    t = time.perf_counter()
    for _ in range(10):
        torch.empty(N * 32).fill_(1.0)
    fresh = (time.perf_counter() - t) / 10
    t = time.perf_counter()
    for _ in range(10):
        buf.fill_(1.0)
    reused = (time.perf_counter() - t) / 10
    print(f"fill {N * 32 * 4 / 1e6:.0f} MB: fresh", fresh * 1e3, "ms, reused", reused * 1e3, "ms")


if __name__ == "__main__":
    main()
