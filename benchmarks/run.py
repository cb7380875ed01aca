"""Benchmarks of every op: this project's C++ path and torch path, kornia, torch.compile, vmap(jacrev).

Run with ``make bench`` (about 10 minutes on 2 cores). Everything is measured side by
side in one run and reported as ratios to the C++ path; absolute times on a shared
machine are noise. Writes ``benchmarks/results.md`` and ``benchmarks/results.png``, then
runs ``benchmarks/bench_refine.py`` when it exists and links its section.

Setups (N = batch size): per-element inputs everywhere, except a camera / homography /
affine map shared by all N points (its gradient is then reduced over the batch).
``torch.compile`` compiles the plain torch-path math (``REGISTRY[name].value``, autograd by
AOTAutograd; the public torch path cannot be traced fullgraph: Dynamo rejects the custom
jvp of its autograd.Function); it is timed for the four target ops in float32.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

import torch_imgeom
from torch_imgeom import jacobians as explicit_jacobians
from torch_imgeom._op import REGISTRY, sample_inputs

HERE = Path(__file__).resolve().parent
SIZES = [100, 10_000, 1_000_000]
DTYPES = [torch.float32, torch.float64]
TARGET_OPS = ["rotate_angle_axis", "project_points", "project_points_normalized", "apply_homography"]

try:
    import kornia
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix, convert_points_from_homogeneous
except ImportError:  # kornia columns are left empty
    kornia = None


# --- inputs ----------------------------------------------------------------------------------


def make_inputs(name: str, n: int, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    """The op's own sample inputs (its declaration): n per-element rows, matrix arguments
    (P, H, A: one camera, homography or map for all points) shared by the batch."""
    op = REGISTRY[name]
    batches = [() if len(arg.tail) == 2 else (n,) for arg in op.args]
    return sample_inputs(op, batches, dtype, seed=0)


def per_element(x: torch.Tensor, n: int) -> bool:
    return x.dim() > 0 and x.shape[0] == n and n > 1


# --- implementations ----------------------------------------------------------------------------


def public(name: str):
    return getattr(torch_imgeom, name)


def kornia_fn(name: str):
    """kornia's closest autograd equivalent, or None."""
    if kornia is None:
        return None
    if name == "rotate_angle_axis":
        return lambda omega, v: (axis_angle_to_rotation_matrix(omega) @ v.unsqueeze(-1)).squeeze(-1)
    if name == "angle_axis_to_rotation_matrix":
        return axis_angle_to_rotation_matrix
    if name in ("project_points", "apply_homography"):
        return lambda M, x: convert_points_from_homogeneous(x @ M.transpose(-1, -2))
    if name == "project_points_normalized":
        return lambda omega, t, X: convert_points_from_homogeneous(
            (axis_angle_to_rotation_matrix(omega) @ X.unsqueeze(-1)).squeeze(-1) + t
        )
    return None


def _timeit(fn, budget: float, max_reps: int) -> float:
    """Median seconds of fn() after one warm-up, repeated until ``budget`` seconds or max_reps."""
    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_reps and (len(times) < 3 or time.perf_counter() - start < budget):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def forward_task(fn, inputs):
    def run():
        with torch.no_grad():
            fn(*inputs)

    return run


def backward_task(fn, inputs):
    leaves = [x.detach().clone().requires_grad_(True) for x in inputs]
    with torch.no_grad():
        out_shape = fn(*inputs).shape
    cotangent = torch.randn(out_shape, generator=torch.Generator().manual_seed(1), dtype=inputs[0].dtype)

    def run():
        out = fn(*leaves)
        torch.autograd.grad(out, leaves, cotangent)

    return run


def vmap_jacrev_task(name, inputs, n):
    value = REGISTRY[name].value
    in_dims = tuple(0 if per_element(x, n) else None for x in inputs)
    jac = torch.func.vmap(torch.func.jacrev(value, argnums=tuple(range(len(inputs)))), in_dims=in_dims)
    if REGISTRY[name].elementwise:  # sinc: elementwise, vmap over scalars
        jac = torch.func.vmap(torch.func.grad(value), in_dims=in_dims)

    def run():
        with torch.no_grad():
            jac(*inputs)

    return run


# --- memory-traffic bound -------------------------------------------------------------------------


def copy_bandwidth() -> float:
    """Bytes per second of a large copy (read + write), measured in this run."""
    src = torch.empty(64 * 2**20, dtype=torch.float32).uniform_()
    dst = torch.empty_like(src)
    seconds = _timeit(lambda: dst.copy_(src), 1.0, 20)
    return 2 * src.numel() * src.element_size() / seconds


def forward_bytes_per_element(name: str, inputs, n: int) -> int:
    """Bytes read (per-element inputs) plus written (the value) per element."""
    with torch.no_grad():
        out = REGISTRY[name].value(*inputs)
    read = sum(x[0].numel() * x.element_size() for x in inputs if per_element(x, n))
    return read + out[0].numel() * out.element_size() if out.dim() > 1 else read + out.element_size()


# --- the run ---------------------------------------------------------------------------------------


def measure(quick: bool) -> tuple[list[dict], float]:
    torch.set_num_threads(2)
    bandwidth = copy_bandwidth()
    rows: list[dict] = []
    sizes = [100, 10_000] if quick else SIZES
    for name in REGISTRY:
        for dtype in DTYPES:
            compiled = {}
            if name in TARGET_OPS and dtype == torch.float32:
                compiled["forward"] = torch.compile(REGISTRY[name].value, dynamic=True)
                compiled["forward+backward"] = compiled["forward"]
            for n in sizes:
                inputs = make_inputs(name, n, dtype)
                big = n >= 1_000_000
                budget, reps = (0.5, 5) if big else (0.3, 50)
                row = {"op": name, "N": n, "dtype": str(dtype).replace("torch.", "")}
                for task in ("forward", "forward+backward", "jacobians"):
                    cell: dict[str, float | None] = {}
                    for impl, backend in (("cpp", "cpp"), ("torch", "torch")):
                        with torch_imgeom.use_backend(backend):
                            if task == "jacobians":
                                jac_fn = getattr(explicit_jacobians, name)
                                cell[impl] = _timeit(forward_task(jac_fn, inputs), budget, reps)
                            else:
                                make = forward_task if task == "forward" else backward_task
                                cell[impl] = _timeit(make(public(name), inputs), budget, reps)
                    kfn = kornia_fn(name)
                    if task != "jacobians":
                        make = forward_task if task == "forward" else backward_task
                        cell["kornia"] = _timeit(make(kfn, inputs), budget, reps) if kfn else None
                        cell["compile"] = (
                            _timeit(make(compiled[task], inputs), budget, reps) if task in compiled else None
                        )
                    else:
                        cell["vmap_jacrev"] = _timeit(vmap_jacrev_task(name, inputs, n), budget, 3 if big else reps)
                    if task == "forward":
                        cell["bound"] = forward_bytes_per_element(name, inputs, n) * n / bandwidth
                    row[task] = cell
                rows.append(row)
                print(
                    f"{name:34s} {row['dtype']:8s} N={n:>8d} "
                    + "  ".join(
                        f"{task}: " + " ".join(f"{k}={v * 1e3:.3g}ms" for k, v in row[task].items() if v is not None)
                        for task in ("forward", "forward+backward", "jacobians")
                    ),
                    flush=True,
                )
    return rows, bandwidth


def _ms(x: float | None) -> str:
    return "" if x is None else f"{x * 1e3:.3g}"


def _ratio(x: float | None, ref: float) -> str:
    return "" if x is None else f"{x / ref:.1f}x"


def write_results(rows: list[dict], bandwidth: float) -> str:
    lines = [
        "# Benchmarks",
        "",
        f"Generated by `make bench` (`benchmarks/run.py`) on {datetime.date.today().isoformat()}.",
        "",
        f"- Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads "
        f"(`torch.set_num_threads`), {_cpu_model()}",
        f"- Versions: Python {platform.python_version()}, torch {torch.__version__}, "
        f"kornia {getattr(kornia, '__version__', 'not installed')}, torch_imgeom {torch_imgeom.__version__}",
        f"- Copy bandwidth measured in this run: {bandwidth / 1e9:.2f} GB/s (read + write)",
        f"- Load average (1, 5, 15 min) at the end of the op benchmarks: {_load_average()} "
        "(other jobs share the 2 cores: ratios are of runs measured side by side, still noisy)",
        "- Times are medians in ms; `x` columns are the time of that implementation over the C++ path's "
        "(higher = the C++ path is faster). `bound` is the memory-traffic bound of the forward: bytes read "
        "and written per element times N over the copy bandwidth; `cpp/bound` is how far the C++ forward is from it.",
        "- Inputs: per-element, except a camera / homography / affine map shared by all N points. "
        "`compile` is `torch.compile(dynamic=True)` of the plain torch-path math (four target ops, float32).",
        "",
    ]
    lines += _targets(rows)
    lines += ["", "## All measurements", ""]
    header = (
        "| op | dtype | N | fwd cpp | fwd torch | fwd kornia | fwd compile | bound | cpp/bound "
        "| f+b cpp | f+b torch | f+b kornia | f+b compile | jac cpp | jac torch | vmap(jacrev) |"
    )
    lines += [header, "|" + "---|" * 16]
    for r in rows:
        f, b, j = r["forward"], r["forward+backward"], r["jacobians"]
        lines.append(
            f"| {r['op']} | {r['dtype']} | {r['N']:.0e} | {_ms(f['cpp'])} | {_ratio(f['torch'], f['cpp'])} "
            f"| {_ratio(f['kornia'], f['cpp'])} | {_ratio(f['compile'], f['cpp'])} | {_ms(f['bound'])} "
            f"| {f['cpp'] / f['bound']:.1f} | {_ms(b['cpp'])} | {_ratio(b['torch'], b['cpp'])} "
            f"| {_ratio(b['kornia'], b['cpp'])} | {_ratio(b['compile'], b['cpp'])} | {_ms(j['cpp'])} "
            f"| {_ratio(j['torch'], j['cpp'])} | {_ratio(j['vmap_jacrev'], j['cpp'])} |"
        )
    lines += ["", "(`fwd cpp`, `f+b cpp`, `jac cpp`, `bound`: ms; the other columns: ratio to the C++ path.)", ""]
    lines += ["![speedups at N = 1e6, float32](results.png)", ""]
    return "\n".join(lines)


def _load_average() -> str:
    try:
        return ", ".join(f"{x:.2f}" for x in __import__("os").getloadavg())
    except OSError:
        return "unknown"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def _targets(rows: list[dict]) -> list[str]:
    big = {r["op"]: r for r in rows if r["N"] == 1_000_000 and r["dtype"] == "float32"}
    if not big:
        return ["(quick run: no N = 1e6 rows, targets not evaluated)"]
    out = ["## Targets (N = 1e6, float32, 2 threads)", "", "| op | target | measured | met |", "|---|---|---|---|"]
    for name in TARGET_OPS:
        b = big[name]["forward+backward"]
        if b["kornia"] is not None:
            r = b["kornia"] / b["cpp"]
            out.append(
                f"| {name} | forward+backward >= 20x faster than kornia | {r:.1f}x | {'yes' if r >= 20 else 'NO'} |"
            )
        r = b["torch"] / b["cpp"]
        out.append(
            f"| {name} | forward+backward >= 5x faster than the torch path | {r:.1f}x | {'yes' if r >= 5 else 'NO'} |"
        )
    for name, row in big.items():
        j = row["jacobians"]
        r = j["vmap_jacrev"] / j["cpp"]
        out.append(f"| {name} | Jacobians >= 50x faster than vmap(jacrev) | {r:.1f}x | {'yes' if r >= 50 else 'NO'} |")
    for name, row in big.items():
        f = row["forward"]
        r = f["cpp"] / f["bound"]
        out.append(
            f"| {name} | forward within 3x of the memory-traffic bound | {r:.1f}x the bound "
            f"| {'yes' if r <= 3 else 'NO'} |"
        )
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    big = [r for r in rows if r["N"] == 1_000_000 and r["dtype"] == "float32"]
    if not big:
        return
    names = [r["op"] for r in big]
    series = [
        ("f+b: torch path / cpp", [r["forward+backward"]["torch"] / r["forward+backward"]["cpp"] for r in big]),
        (
            "f+b: kornia / cpp",
            [(r["forward+backward"]["kornia"] or float("nan")) / r["forward+backward"]["cpp"] for r in big],
        ),
        ("jac: vmap(jacrev) / cpp", [r["jacobians"]["vmap_jacrev"] / r["jacobians"]["cpp"] for r in big]),
        ("fwd: cpp / memory bound", [r["forward"]["cpp"] / r["forward"]["bound"] for r in big]),
    ]
    fig, ax = plt.subplots(figsize=(12, 5))
    width = 0.2
    for k, (label, values) in enumerate(series):
        ax.bar([i + (k - 1.5) * width for i in range(len(names))], values, width, label=label)
    ax.set_yscale("log")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("ratio (log scale)")
    ax.set_title("N = 1e6, float32, 2 threads: speedup of the C++ path, and C++ forward over the memory bound")
    ax.axhline(1.0, color="black", linewidth=0.5)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N <= 1e4 only, results not written")
    parser.add_argument("--ops-only", action="store_true", help="do not run benchmarks/bench_refine.py")
    args = parser.parse_args()
    if not torch_imgeom.has_cpp_extension():
        raise SystemExit(f"the C++ extension is not built: {torch_imgeom.cpp_extension_error()}")
    rows, bandwidth = measure(args.quick)
    if args.quick:
        return
    text = write_results(rows, bandwidth)
    plot(rows, HERE / "results.png")
    refine = HERE / "bench_refine.py"
    if refine.exists() and not args.ops_only:
        subprocess.run([sys.executable, str(refine)], check=True)
    refine_md = HERE / "results_refine.md"
    if refine_md.exists():
        text += "\n## Refinement benchmarks\n\nSee [results_refine.md](results_refine.md), included here:\n\n"
        text += refine_md.read_text()
    (HERE / "results.md").write_text(text)
    print(f"wrote {HERE / 'results.md'}")


if __name__ == "__main__":
    main()
