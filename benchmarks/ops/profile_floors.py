"""Where the floor of each op kernel is (benchmarks/ops/profile.md): compute or memory traffic.

For every op with C++ kernels, float32, N = 1e6 per-element rows (matrix arguments shared, as in
bench_ops.py), on 1 and 2 threads, interleaved:

- the forward with the lane loops and one element at a time (``_set_lanes``), and the backward;
- the forward on N = 65,536 rows, repeated to 1e6 (inputs and output in L2: no memory traffic
  to speak of). When it takes about as long as the 1e6 forward, the kernel is compute bound:
  its floor is its arithmetic, and no memory or page trick moves it;
- the memory-traffic bounds (bytes moved over this run's copy bandwidth) of the forward, of a
  forward+backward (kornia's forward+backward against it) and of the explicit Jacobians (inputs
  read, value and Jacobians written), beside the Jacobian kernel's time: fresh results, and
  written into buffers allocated once (``<op>_jacobians_out``, the ``out=`` of the public functions).

Writes benchmarks/ops/results_floors.md (or --output).
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
from pathlib import Path

import torch

import torch_imgeom
from torch_imgeom._op import REGISTRY

HERE = Path(__file__).resolve().parent
import bench_ops  # noqa: E402  (benchmarks/ops/bench_ops.py, beside this file)

sys.path.insert(0, str(HERE.parent))  # benchmarks/: harness.py
from harness import CAMERA_REPRESENTATIVES, is_camera_model_op  # noqa: E402

N = 1_000_000
CACHED = 65_536


def _bytes(x: torch.Tensor, n: int) -> int:
    return x[0].numel() * x.element_size() if bench_ops.per_element(x, n) else 0


def traffic(name: str, inputs: tuple[torch.Tensor, ...], n: int) -> tuple[int, int]:
    """Bytes per element of the forward (inputs read, value written) and of a forward+backward
    (that, plus the inputs and the incoming gradient read again and a gradient per per-element
    input written)."""
    fwd = bench_ops.forward_bytes_per_element(name, inputs, n)
    with torch.no_grad():
        value = REGISTRY[name].value(*inputs)
    grad_in = value[0].numel() * value.element_size() if value.dim() > 1 else value.element_size()
    per_input = sum(_bytes(x, n) for x in inputs)
    return fwd, fwd + per_input + grad_in + per_input


def jacobian_traffic(name: str, inputs: tuple[torch.Tensor, ...], n: int) -> int:
    """Bytes per element of the explicit Jacobians: per-element inputs read, value and Jacobians written."""
    with torch.no_grad():
        value, *jacs = raw_jacobians(name)(*inputs)
    return sum(_bytes(x, n) for x in (*inputs, value, *jacs))


def lanes(on: bool, fn):
    def call():
        previous = torch.ops.torch_imgeom._set_lanes(on)
        try:
            fn()
        finally:
            torch.ops.torch_imgeom._set_lanes(previous)

    return call


def raw_jacobians(name: str, out: bool = False):
    return getattr(torch.ops.torch_imgeom, name + ("_jacobians_out" if out else "_jacobians"))


def repeated(fn, times: int):
    def call():
        for _ in range(times):
            fn()

    return call


def measure(name: str, threads: int, bandwidth: float, budget: float = 2.0) -> dict:
    inputs = bench_ops.make_inputs(name, N, torch.float32)
    small = bench_ops.make_inputs(name, CACHED, torch.float32)
    public = bench_ops.public(name)
    raw = getattr(torch.ops.torch_imgeom, name)
    tasks = {
        "fwd lanes": lanes(True, bench_ops.forward_task(raw, inputs)),
        "fwd one": lanes(False, bench_ops.forward_task(raw, inputs)),
        "fwd cached": lanes(True, repeated(bench_ops.forward_task(raw, small), N // CACHED)),
        "f+b": bench_ops.with_backend("cpp", bench_ops.backward_task(public, inputs)),
        "jac": bench_ops.forward_task(raw_jacobians(name), inputs),
    }
    with torch.no_grad():  # out=: the results' buffers allocated once and rewritten (no fresh pages)
        buffers = dict(zip(REGISTRY[name].result_names, raw_jacobians(name)(*inputs), strict=True))
    tasks["jac out"] = bench_ops.forward_task(lambda *xs: raw_jacobians(name, out=True)(*xs, **buffers), inputs)
    kornia = bench_ops.kornia_fn(name)
    if kornia is not None:
        tasks["f+b kornia"] = bench_ops.backward_task(kornia, inputs)
    with bench_ops.num_threads(threads):
        medians, failures = bench_ops._timeit_interleaved(tasks, budget, dict.fromkeys(tasks, 15))
    assert not failures, failures
    fwd_bytes, fb_bytes = traffic(name, inputs, N)
    row = {key: value * 1e3 for key, value in medians.items()}
    row["fwd bound"] = fwd_bytes * N / bandwidth * 1e3
    row["f+b bound"] = fb_bytes * N / bandwidth * 1e3
    row["jac bound"] = jacobian_traffic(name, inputs, N) * N / bandwidth * 1e3
    row["fwd cached"] *= N / (CACHED * (N // CACHED))
    return row


def table(rows: dict[tuple[str, int], dict]) -> list[str]:
    out = [
        "| op | threads | fwd lanes | fwd one at a time | lanes gain | fwd in L2 | fwd bound | fwd / bound |"
        " in L2 / bound | f+b cpp | f+b kornia | f+b bound | kornia / f+b bound | jac cpp | jac out= | jac bound"
        " | jac out= / bound |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (name, threads), r in rows.items():
        kornia = r.get("f+b kornia")
        kornia_cells = ("", "") if kornia is None else (f"{kornia:.2f}", f"{kornia / r['f+b bound']:.1f}x")
        out.append(
            f"| {name} | {threads} | {r['fwd lanes']:.2f} | {r['fwd one']:.2f} | {r['fwd one'] / r['fwd lanes']:.1f}x"
            f" | {r['fwd cached']:.2f} | {r['fwd bound']:.2f} | {r['fwd lanes'] / r['fwd bound']:.1f}x"
            f" | {r['fwd cached'] / r['fwd bound']:.1f}x | {r['f+b']:.2f}"
            f" | {kornia_cells[0]} | {r['f+b bound']:.2f} | {kornia_cells[1]} | {r['jac']:.2f} | {r['jac out']:.2f}"
            f" | {r['jac bound']:.2f} | {r['jac out'] / r['jac bound']:.1f}x |"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=HERE / "results_floors.md")
    parser.add_argument("--quick", action="store_true", help="0.5 s per op and thread count, not 2 s")
    parser.add_argument(
        "--all-cameras", action="store_true", help=f"every camera model, not only {', '.join(CAMERA_REPRESENTATIVES)}"
    )
    args = parser.parse_args()
    if not torch_imgeom.has_cpp_extension():
        raise SystemExit("profile_floors.py needs the C++ extension")
    names = [name for name, op in REGISTRY.items() if op.cpp]
    if not args.all_cameras:  # the 18 camera models share their loops: two stand for them
        names = [name for name in names if not is_camera_model_op(name) or name in CAMERA_REPRESENTATIVES]
    budget = 0.5 if args.quick else 2.0
    rows: dict[tuple[str, int], dict] = {}
    load = os.getloadavg()
    for threads in (1, 2):
        with bench_ops.num_threads(threads):
            bandwidth = bench_ops.copy_bandwidth()
        for name in names:
            rows[name, threads] = measure(name, threads, bandwidth, budget)
            print(name, threads, {k: round(v, 2) for k, v in rows[name, threads].items()}, flush=True)
    lines = [
        "# Floors of the op kernels",
        "",
        f"Generated by `benchmarks/ops/profile_floors.py{' --quick' if args.quick else ''}` on"
        f" {datetime.date.today()}, {bench_ops._cpu_model()},"
        f" load average {load[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end.",
        "",
        "float32, N = 1e6 per-element rows, matrix arguments shared; medians in ms, interleaved."
        " `fwd in L2`: the forward on 65,536 rows (in L2), repeated to 1e6 rows. The bounds are bytes"
        " moved over this run's copy bandwidth on the row's threads; `f+b` reads the inputs and the"
        " incoming gradient again and writes one gradient per per-element input. `jac out=`: the"
        " Jacobian kernel writing into buffers allocated once (`<op>_jacobians_out`), as an LM loop"
        " calls it; `jac cpp` allocates fresh results on every call (page faults on first write).",
        "",
        *table(rows),
        "",
    ]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text("\n".join(lines))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
