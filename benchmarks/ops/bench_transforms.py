"""The transform matrix, timed: every composition of ``torch_imgeom._compositions`` on every op, both backends.

    python benchmarks/ops/bench_transforms.py [--n 10000] [--all-cameras] [--out benchmarks/ops/results_transforms.md]
                                          [--ops NAME ...] [--compositions NAME ...]

Each cell is the time of one call of the composition over a batch of ``n`` samples (float64, 1
thread; the composition run exactly as ``tests/test_transforms.py`` runs it, ``_compositions.run``),
divided by the time of the op's explicit Jacobians (``jacobians.<op>``) on the same batch and
backend. Issue 20's target: ``vmap(jacrev)`` and ``vmap(jacfwd)`` within 3x of the explicit call.
Best of 3 after a warm call. The camera models run two representatives (OPENCV's projection and
unprojection) unless ``--all-cameras``. The second orders run on a tenth of the batch and the third
on a hundredth, once after the warm call (a third order of a camera op takes seconds there); each
ratio is to the explicit call on the same batch.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch

import torch_imgeom
from torch_imgeom import _compositions as comp
from torch_imgeom._op import REGISTRY, sample_inputs

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # benchmarks/: harness.py, targets.py
from harness import CAMERA_REPRESENTATIVES, best, is_camera_model_op

HERE = pathlib.Path(__file__).resolve().parent
#: the batch divisor of a family (the rest: 1)
SMALLER = {"second": 10, "third": 100}


def ops(all_cameras: bool) -> list:
    chosen = []
    for op in REGISTRY.values():
        if is_camera_model_op(op.name) and not all_cameras and op.name not in CAMERA_REPRESENTATIVES:
            continue
        chosen.append(op)
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--all-cameras", action="store_true")
    parser.add_argument("--out", default=str(HERE / "results_transforms.md"))
    parser.add_argument("--ops", nargs="+", help="only these ops (an A/B of a few cells)")
    parser.add_argument("--compositions", nargs="+", help="only these compositions")
    args = parser.parse_args()
    torch.set_num_threads(1)
    compositions = [c for c in comp.COMPOSITIONS if args.compositions is None or c.name in args.compositions]
    names = [c.name for c in compositions]
    lines = [
        "# The transform matrix, timed",
        "",
        f"Batch of {args.n} samples (second orders: {args.n // 10}, third: {args.n // 100}), float64, 1 thread, "
        "best of 3 (second and third orders: one run after a warm one). "
        "Each cell: the composition's time over the explicit Jacobians' (`jacobians.<op>`) on the same batch "
        "and backend; `explicit` in ms. `benchmarks/ops/bench_transforms.py` made it.",
        "",
        "| op | backend | explicit ms | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    worst: dict[tuple[str, str], tuple[float, str]] = {}
    for op in ops(args.all_cameras or args.ops is not None):
        if args.ops is not None and op.name not in args.ops:
            continue
        for backend in ("torch", "cpp") if op.cpp and torch_imgeom.has_cpp_extension() else ("torch",):
            with torch_imgeom.use_backend(backend):
                cells = []
                sizes = {args.n} | {max(1, args.n // d) for d in SMALLER.values()}
                inputs = {n: sample_inputs(op, (n,), torch.float64, seed=0) for n in sizes}
                explicit = {n: best(lambda xs=xs, op=op: op.explicit_jacobians(*xs)) for n, xs in inputs.items()}
                probes = comp.probes_for(op, inputs[args.n], seed=1)
                for c in compositions:
                    n = max(1, args.n // SMALLER.get(c.family, 1))
                    xs = inputs[n]
                    repeat = 1 if c.family in SMALLER else 3
                    t = best(lambda c=c, xs=xs, op=op, probes=probes: comp.apply_to_op(op, c, xs, probes), repeat)
                    ratio = t / explicit[n]
                    cells.append(f"{ratio:.1f}")
                    if c.name in ("vmap(jacrev)", "vmap(jacfwd)"):
                        key = (backend, c.name)
                        if ratio > worst.get(key, (0.0, ""))[0]:
                            worst[key] = (ratio, op.name)
            lines.append(f"| {op.name} | {backend} | {explicit[args.n] * 1e3:.2f} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    lines += ["", "Worst vmap ratios (target <= 3x):", ""]
    lines += [f"- {b}, {name}: {r:.1f}x ({op})" for (b, name), (r, op) in sorted(worst.items())]
    pathlib.Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[-len(worst) - 1 :]))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
