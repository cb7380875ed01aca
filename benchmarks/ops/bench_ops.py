"""Benchmarks of every op: this project's C++ and torch paths against kornia, roma, pypose, torch.compile, vmap(jacrev).

Run with ``make bench`` (about 15 minutes on 2 cores). Everything is measured side by
side in one run, the implementations of one cell interleaved (one call of each in turn,
so a change of load hits them alike), and reported as ratios to the C++ path; absolute
times on a shared machine are noise. Writes ``results.md`` and ``results.png`` (in
``benchmarks/``, or ``--output-dir``), then runs ``benchmarks/refine/bench_refine.py`` and
includes its section and its targets.

Setups (N = batch size): per-element inputs everywhere, except a camera / homography /
affine map shared by all N points (its gradient is then reduced over the batch).
``torch.compile`` compiles the plain torch-path math (``REGISTRY[name].value``, autograd by
AOTAutograd; the public torch path cannot be traced fullgraph: Dynamo rejects the custom
jvp of its autograd.Function); it is timed for the four target ops in float32.
Every row runs on 2 threads (``torch.set_num_threads``); the target ops and
angle_axis_to_rotation_matrix are measured again on 1 thread at the largest N in float32,
right after their 2-thread row.

Peers of the rotation ops (rotate_angle_axis, angle_axis_to_rotation_matrix,
project_points_normalized): kornia (rotation matrix, then matrix-vector product), roma
(``rotvec_to_rotmat`` then the product; and the quaternion action
``quat_action(rotvec_to_unitquat(omega), v)``), pypose (``pp.so3(omega).Exp().Act(v)``,
``.matrix()``; ``pp.homo2cart`` to dehomogenize). A peer that cannot be imported shows "-"
and the reason is printed and written to results.md. Each peer's value and gradients are
checked against the C++ path's before it is timed (the "Do the peers compute the same thing?"
table).

Each row records the 1-minute load average and ``others``, the cores that everything but this
run used while the row was measured (/proc/stat); rows beside another job are marked, since
torch's OpenMP regions then wait for descheduled threads and the 2-thread ratios lean toward
the C++ path.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib.metadata
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

import torch_imgeom
from torch_imgeom import jacobians as explicit_jacobians
from torch_imgeom._op import REGISTRY, sample_inputs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: harness.py, targets.py
from harness import CAMERA_REPRESENTATIVES, is_camera_model_op
from targets import target_row

HERE = Path(__file__).resolve().parent
SIZES = [100, 10_000, 1_000_000]
QUICK_SIZES = [100, 10_000]
DTYPES = [torch.float32, torch.float64]
THREADS = 2
TARGET_OPS = ["rotate_angle_axis", "project_points", "project_points_normalized", "apply_homography"]
# Measured on 1 thread too (largest N, float32): the target ops and the other op of the kornia target.
ONE_THREAD_OPS = [*TARGET_OPS, "angle_axis_to_rotation_matrix"]
ROTATION_OPS = ["rotate_angle_axis", "angle_axis_to_rotation_matrix", "project_points_normalized"]
PEERS = ("kornia", "roma", "roma_quat", "pypose")
PEER_LABELS = {"kornia": "kornia", "roma": "roma", "roma_quat": "roma quat", "pypose": "pypose"}
FORWARD_TARGET = 2.0  # forward within 2x of the memory-traffic bound
KORNIA_TARGETS = {  # forward+backward this many times faster than kornia
    "rotate_angle_axis": 30.0,
    "angle_axis_to_rotation_matrix": 30.0,
    "project_points_normalized": 30.0,
    "project_points": 10.0,
    "apply_homography": 10.0,
}
# The rotation rows of the target are for 2 threads; the projection rows name none: both are checked.
KORNIA_TARGET_THREADS = dict.fromkeys(
    ["rotate_angle_axis", "angle_axis_to_rotation_matrix", "project_points_normalized"], (2,)
)
JACREV_TARGET = 100.0  # explicit Jacobians this many times faster than vmap(jacrev)


def _optional(module: str, dist: str) -> tuple[object | None, str]:
    """(module, version) or (None, why it is missing)."""
    try:
        mod = __import__(module)
    except Exception as error:  # any import failure: the column shows "-"
        return None, f"not importable ({type(error).__name__}: {error})"
    try:
        return mod, importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return mod, getattr(mod, "__version__", "unknown version")


kornia, KORNIA_VERSION = _optional("kornia", "kornia")
if kornia is not None:
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix, convert_points_from_homogeneous
roma, ROMA_VERSION = _optional("roma", "roma")
pp, PYPOSE_VERSION = _optional("pypose", "pypose")
PEER_STATUS = {"kornia": (kornia, KORNIA_VERSION), "roma": (roma, ROMA_VERSION), "pypose": (pp, PYPOSE_VERSION)}


def peer_missing(peer: str) -> str | None:
    """Why a peer's library is missing, or None when it is there."""
    module, text = PEER_STATUS["roma" if peer == "roma_quat" else peer]
    return None if module is not None else text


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
    """The op as users call it: ``torch_imgeom.<name>``, or its registry entry for the camera models'
    ops (``project_opencv``: callable, reached through ``torch_imgeom.cameras``'s models)."""
    return getattr(torch_imgeom, name, None) or REGISTRY[name]


def _matvec(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (R @ v.unsqueeze(-1)).squeeze(-1)


def _dehomogenize(x: torch.Tensor) -> torch.Tensor:
    return x[..., :-1] / x[..., -1:]


def kornia_fn(name: str):
    """kornia's closest autograd equivalent, or None."""
    if kornia is None:
        return None
    if name == "rotate_angle_axis":
        return lambda omega, v: _matvec(axis_angle_to_rotation_matrix(omega), v)
    if name == "angle_axis_to_rotation_matrix":
        return axis_angle_to_rotation_matrix
    if name in ("project_points", "apply_homography"):
        return lambda M, x: convert_points_from_homogeneous(x @ M.transpose(-1, -2))
    if name == "project_points_normalized":
        return lambda omega, t, X: convert_points_from_homogeneous(_matvec(axis_angle_to_rotation_matrix(omega), X) + t)
    return None


def roma_fn(name: str, quaternion: bool = False):
    """roma: the rotation matrix and a product, or (``quaternion``) the unit quaternion's action."""
    if roma is None or name not in ROTATION_OPS:
        return None
    if quaternion:
        if name == "angle_axis_to_rotation_matrix":
            return None

        def rotate(omega, v):
            return roma.quat_action(roma.rotvec_to_unitquat(omega), v, is_normalized=True)
    else:
        if name == "angle_axis_to_rotation_matrix":
            return roma.rotvec_to_rotmat

        def rotate(omega, v):
            return _matvec(roma.rotvec_to_rotmat(omega), v)

    if name == "rotate_angle_axis":
        return rotate
    return lambda omega, t, X: _dehomogenize(rotate(omega, X) + t)  # roma has no dehomogenization


def pypose_fn(name: str):
    """pypose: so3 -> SO3 (a unit quaternion LieTensor), its action or its matrix."""
    if pp is None or name not in ROTATION_OPS:
        return None
    if name == "rotate_angle_axis":
        return lambda omega, v: pp.so3(omega).Exp().Act(v)
    if name == "angle_axis_to_rotation_matrix":
        return lambda omega: pp.so3(omega).Exp().matrix()
    return lambda omega, t, X: pp.homo2cart(pp.so3(omega).Exp().Act(X) + t)


def peer_fns(name: str) -> dict[str, Callable | None]:
    return {
        "kornia": kornia_fn(name),
        "roma": roma_fn(name),
        "roma_quat": roma_fn(name, quaternion=True),
        "pypose": pypose_fn(name),
    }


def applies(peer: str, name: str) -> bool:
    """The peer has an equivalent of the op (whether or not its library is installed)."""
    if peer == "kornia":
        return name in KORNIA_TARGETS
    if peer == "roma_quat":
        return name in ROTATION_OPS and name != "angle_axis_to_rotation_matrix"
    return name in ROTATION_OPS


def per_element_fn(fn, inputs: tuple[torch.Tensor, ...], n: int):
    """fn of batched arguments as a function of one element (for vmap): per-element inputs
    get a batch of one, shared ones pass as they are."""
    flags = [per_element(x, n) for x in inputs]

    def one(*xs):
        return fn(*(x.unsqueeze(0) if f else x for x, f in zip(xs, flags, strict=True))).squeeze(0)

    return one


# --- agreement ------------------------------------------------------------------------------------

# A peer counts as computing the same thing when its value and its gradients (with the cotangent of
# the timing) are within this of the C++ path's, relative to the largest magnitude of the C++ result.
AGREEMENT_TOL = {torch.float32: 1e-4, torch.float64: 1e-8}


def _plain(x: torch.Tensor) -> torch.Tensor:
    return torch.Tensor.as_subclass(x, torch.Tensor)  # pypose's LieTensor -> a plain tensor


def _value_and_grads(fn, inputs, cotangent) -> list[torch.Tensor]:
    leaves = [x.detach().clone().requires_grad_(True) for x in inputs]
    out = _plain(fn(*leaves))
    grads = torch.autograd.grad(out, leaves, cotangent, allow_unused=True)
    grads = [torch.zeros_like(x) if g is None else _plain(g) for x, g in zip(leaves, grads, strict=True)]
    return [out.detach(), *grads]


def peer_agreement(name: str, inputs, peers: dict[str, Callable | None]) -> dict[str, float | str]:
    """Each peer's largest relative difference from the C++ path (value, then every input's gradient),
    or the error it raised."""
    with torch_imgeom.use_backend("cpp"), torch.no_grad():
        shape = public(name)(*inputs).shape
    cotangent = torch.randn(shape, generator=torch.Generator().manual_seed(1), dtype=inputs[0].dtype)
    with torch_imgeom.use_backend("cpp"):
        ref = _value_and_grads(public(name), inputs, cotangent)
    out: dict[str, float | str] = {}
    for peer, fn in peers.items():
        if fn is None:
            continue
        try:
            theirs = _value_and_grads(fn, inputs, cotangent)
        except Exception as error:  # the timing reports it as a failure too
            out[peer] = f"{type(error).__name__}"
            continue
        diff = 0.0
        for a, b in zip(theirs, ref, strict=True):
            if a.shape != b.shape:
                diff = float("inf")
                break
            diff = max(diff, float((a - b).abs().max() / b.abs().max().clamp_min(1.0)))
        out[peer] = diff
    return out


# --- timing ----------------------------------------------------------------------------------------


def _timeit_interleaved(
    fns: dict[str, Callable[[], None]], budget: float, max_reps: dict[str, int]
) -> tuple[dict[str, float], dict[str, str]]:
    """Median seconds of each fn, called in turn (one call of each a round) after one warm-up each;
    each is repeated until it has spent ``budget`` seconds (at least 3 calls) or made its max_reps.
    A fn that raises in its warm-up is left out: (medians, {name: the error})."""
    failures: dict[str, str] = {}
    for key, fn in fns.items():
        try:
            fn()
        except Exception as error:  # a peer that cannot run this case: reported, not fatal
            failures[key] = f"{type(error).__name__}: {str(error).splitlines()[0][:200] if str(error) else ''}"
    times: dict[str, list[float]] = {key: [] for key in fns if key not in failures}
    active = list(times)
    while active:
        for key in active:
            t0 = time.perf_counter()
            fns[key]()
            times[key].append(time.perf_counter() - t0)
        active = [
            key
            for key in active
            if len(times[key]) < max_reps[key] and (len(times[key]) < 3 or sum(times[key]) < budget)
        ]
    return {key: statistics.median(v) for key, v in times.items()}, failures


def with_backend(backend: str, fn: Callable[[], None]) -> Callable[[], None]:
    def run():
        with torch_imgeom.use_backend(backend):
            fn()

    return run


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


def lazy_backward_task(fn, inputs):
    """backward_task, built on the first call (its setup runs fn, which may raise: in the warm-up)."""
    task: list[Callable[[], None]] = []

    def run():
        if not task:
            task.append(backward_task(fn, inputs))
        task[0]()

    return run


def vmap_jacrev_task(fn, inputs, n, elementwise: bool = False):
    in_dims = tuple(0 if per_element(x, n) else None for x in inputs)
    if elementwise:  # sinc: elementwise, vmap over scalars
        jac = torch.func.vmap(torch.func.grad(fn), in_dims=in_dims)
    else:
        jac = torch.func.vmap(torch.func.jacrev(fn, argnums=tuple(range(len(inputs)))), in_dims=in_dims)

    def run():
        with torch.no_grad():
            jac(*inputs)

    return run


@contextlib.contextmanager
def num_threads(k: int) -> Iterator[None]:
    old = torch.get_num_threads()
    torch.set_num_threads(k)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def compiled_value(name: str, dtype: torch.dtype):
    """torch.compile of the plain torch-path math, for the target ops in float32, else None.

    Inductor's C++ kernels take their OpenMP thread count when they are generated, not when
    they run: each call starts from a fresh Dynamo cache with ``cpp.threads`` set to the
    current thread count (a key of Inductor's graph cache, so no kernel of the other count
    is reused)."""
    if name not in TARGET_OPS or dtype != torch.float32:
        return None
    import torch._inductor.config as inductor_config

    torch._dynamo.reset()
    inductor_config.cpp.threads = torch.get_num_threads()
    return torch.compile(REGISTRY[name].value, dynamic=True)


# --- memory-traffic bound -------------------------------------------------------------------------


def copy_bandwidth() -> float:
    """Bytes per second of a large copy (read + write) on the current threads, measured in this run."""
    src = torch.empty(64 * 2**20, dtype=torch.float32).uniform_()
    dst = torch.empty_like(src)
    medians, _ = _timeit_interleaved({"copy": lambda: dst.copy_(src)}, 1.0, {"copy": 20})
    return 2 * src.numel() * src.element_size() / medians["copy"]


def forward_bytes_per_element(name: str, inputs, n: int) -> int:
    """Bytes read (per-element inputs) plus written (the value) per element."""
    with torch.no_grad():
        out = REGISTRY[name].value(*inputs)
    read = sum(x[0].numel() * x.element_size() for x in inputs if per_element(x, n))
    return read + out[0].numel() * out.element_size() if out.dim() > 1 else read + out.element_size()


# --- the run ---------------------------------------------------------------------------------------


def cpu_seconds() -> tuple[float, float, float] | None:
    """(wall, busy CPU seconds of the whole machine incl. steal, CPU seconds of this process) so far."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except (OSError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields
    own = os.times()
    busy = (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")
    return time.perf_counter(), busy, own.user + own.system


def others_cores(start: tuple[float, float, float] | None) -> float | None:
    """Cores used on average by everything but this process (other jobs, the hypervisor) since start."""
    end = cpu_seconds()
    if start is None or end is None or end[0] <= start[0]:
        return None
    return max(0.0, ((end[1] - start[1]) - (end[2] - start[2])) / (end[0] - start[0]))


def measure_row(name: str, dtype: torch.dtype, n: int, inputs, compiled, bandwidth: float) -> dict:
    """One row: forward, forward+backward and Jacobians of every implementation, on the current threads."""
    big = n >= 1_000_000
    budget, reps = (0.5, 5) if big else (0.3, 50)
    row: dict = {
        "op": name,
        "N": n,
        "dtype": str(dtype).replace("torch.", ""),
        "threads": torch.get_num_threads(),
        "load": os.getloadavg()[0],
        "failures": {},
    }
    start = cpu_seconds()
    peers = peer_fns(name)
    row["agreement"] = peer_agreement(name, inputs, peers)
    tol = AGREEMENT_TOL[dtype]
    for peer, diff in row["agreement"].items():
        if not isinstance(diff, float) or diff > tol:
            print(f"  {name} {row['dtype']} N={n}: {peer} differs from the C++ path: {diff}", flush=True)
    for task in ("forward", "forward+backward"):
        make = forward_task if task == "forward" else lazy_backward_task
        fns = {impl: with_backend(impl, make(public(name), inputs)) for impl in ("cpp", "torch")}
        for peer, fn in peers.items():
            if fn is not None:
                fns[peer] = make(fn, inputs)
        if compiled is not None:
            fns["compile"] = make(compiled, inputs)
        cell, failures = _timeit_interleaved(fns, budget, dict.fromkeys(fns, reps))
        for impl in (*PEERS, "compile"):
            cell.setdefault(impl, None)
        row["failures"].update({(task, impl): why for impl, why in failures.items()})
        if task == "forward":
            cell["bound"] = forward_bytes_per_element(name, inputs, n) * n / bandwidth
        row[task] = cell
    op = REGISTRY[name]
    jac_fn = getattr(explicit_jacobians, name)
    fns = {impl: with_backend(impl, forward_task(jac_fn, inputs)) for impl in ("cpp", "torch")}
    with torch.no_grad(), torch_imgeom.use_backend("cpp"):  # out=: buffers allocated once, as an LM loop does
        buffers = tuple(torch.empty_like(r) for r in jac_fn(*inputs))
    fns["cpp_out"] = with_backend("cpp", forward_task(lambda *xs: jac_fn(*xs, out=buffers), inputs))
    fns["vmap_jacrev"] = vmap_jacrev_task(op.value, inputs, n, op.elementwise)
    if peers["kornia"] is not None:
        fns["vmap_jacrev_kornia"] = vmap_jacrev_task(per_element_fn(peers["kornia"], inputs, n), inputs, n)
    max_reps = {impl: 3 if big and impl.startswith("vmap") else reps for impl in fns}
    cell, failures = _timeit_interleaved(fns, budget, max_reps)
    cell.setdefault("vmap_jacrev_kornia", None)
    row["failures"].update({("jacobians", impl): why for impl, why in failures.items()})
    row["jacobians"] = cell
    for (task, impl), why in row["failures"].items():
        print(f"  {name} {row['dtype']} N={n} {task} {impl} failed: {why}", flush=True)
    row["others"] = others_cores(start)
    return row


def print_row(row: dict) -> None:
    print(
        f"{row['op']:32s} {row['dtype']:8s} N={row['N']:>8d} t={row['threads']} load {row['load']:.2f} "
        f"others {_cores(row['others'])}  "
        + "  ".join(
            f"{task}: " + " ".join(f"{k}={v * 1e3:.3g}ms" for k, v in row[task].items() if v is not None)
            for task in ("forward", "forward+backward", "jacobians")
        ),
        flush=True,
    )


def measure(
    sizes: list[int], all_cameras: bool = False, only: list[str] | None = None
) -> tuple[list[dict], dict[int, float]]:
    """Every op (or those in ``only``), dtype and N on THREADS threads; ONE_THREAD_OPS at the largest N in
    float32 also on 1. Of the camera models' ops, CAMERA_REPRESENTATIVES only unless ``all_cameras`` (they
    share their loops)."""
    torch.set_num_threads(THREADS)
    bandwidth = {THREADS: copy_bandwidth()}
    with num_threads(1):
        bandwidth[1] = copy_bandwidth()
    rows: list[dict] = []
    for name in REGISTRY:
        if only is not None and name not in only:
            continue
        if only is None and is_camera_model_op(name) and not all_cameras and name not in CAMERA_REPRESENTATIVES:
            continue
        for dtype in DTYPES:
            compiled = compiled_value(name, dtype)
            for n in sizes:
                inputs = make_inputs(name, n, dtype)
                rows.append(measure_row(name, dtype, n, inputs, compiled, bandwidth[THREADS]))
                print_row(rows[-1])
                if n == max(sizes) and dtype == torch.float32 and name in ONE_THREAD_OPS:
                    with num_threads(1):
                        rows.append(measure_row(name, dtype, n, inputs, compiled_value(name, dtype), bandwidth[1]))
                    print_row(rows[-1])  # (the largest N is the last: `compiled` is not used again)
    return rows, bandwidth


# --- the report ------------------------------------------------------------------------------------


def _ms(x: float | None) -> str:
    return "" if x is None else f"{x * 1e3:.3g}"


def _ratio(x: float | None, ref: float) -> str:
    return "" if x is None else f"{x / ref:.1f}x"


def _peer_cell(row: dict, task: str, impl: str) -> str:
    """Ratio to the C++ path; "-" where the library is missing, "failed" where it raised, "" where n/a."""
    value = row[task].get(impl)
    if value is not None:
        return _ratio(value, row[task]["cpp"])
    if (task, impl) in row["failures"]:
        return "failed"
    peer = impl.removeprefix("vmap_jacrev_")
    if peer in PEERS and applies(peer, row["op"]) and peer_missing(peer):
        return "-"
    return ""


def _load_average() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except OSError:
        return None


def _format_load(load: tuple[float, float, float] | None) -> str:
    return "unknown" if load is None else ", ".join(f"{x:.2f}" for x in load)


BUSY_CORES = 0.25  # a row during which other jobs used more than this many cores on average is flagged


def _cores(x: float | None) -> str:
    return "?" if x is None else f"{x:.2f}"


def _busy(row: dict) -> bool:
    return row["others"] is not None and row["others"] > BUSY_CORES


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def write_results(
    rows: list[dict],
    bandwidth: dict[int, float],
    loads: tuple,
    refine_targets: list[dict] | None,
    quick: bool,
) -> str:
    versions = ", ".join(
        f"{peer} {text}" if module is not None else f"{peer} -" for peer, (module, text) in PEER_STATUS.items()
    )
    lines = [
        "# Benchmarks",
        "",
        f"Generated by `make bench` (`benchmarks/ops/bench_ops.py{' --quick' if quick else ''}`) on "
        f"{datetime.date.today().isoformat()}.",
        "",
        f"- Machine: {platform.processor() or platform.machine()}, {_cpu_model()}, {os.cpu_count()} cores; "
        f"{THREADS} threads (`torch.set_num_threads`) unless the `threads` column says 1",
        f"- Versions: Python {platform.python_version()}, torch {torch.__version__}, {versions}, "
        f"torch_imgeom {torch_imgeom.__version__}",
    ]
    for peer, (module, text) in PEER_STATUS.items():
        if module is None:
            lines.append(f"- **{peer} is missing**: {text}; its columns show `-`")
    lines += [
        "- Copy bandwidth measured in this run (read + write): "
        + ", ".join(f"{bandwidth[k] / 1e9:.2f} GB/s on {k} thread{'s' if k > 1 else ''}" for k in sorted(bandwidth)),
        f"- Load average (1, 5, 15 min): {_format_load(loads[0])} at the start, {_format_load(loads[1])} at the "
        "end of the op benchmarks; the `load` column is the 1-minute load average when the row started "
        "(other jobs share the cores: ratios are of runs measured side by side, interleaved, still noisy)",
        f"- `others`: cores used on average by everything but this run while the row was measured (the "
        "machine's busy CPU time, steal included, from /proc/stat, less this process's). "
        f"{sum(map(_busy, rows))} of {len(rows)} rows ran with others above {BUSY_CORES:g} core (marked `*`). "
        f"On {os.cpu_count()} cores such a job makes torch's OpenMP regions (torch path, kornia, roma, pypose, "
        "compile) wait for a descheduled thread, a scheduler slice per parallel region (8 ms measured on a "
        "2-core machine beside one CPU-bound job), "
        "while the C++ path's pool lets the caller take the late thread's chunks: the "
        f"{THREADS}-thread ratios of marked rows overstate the C++ path's lead (the 1-thread rows are not "
        "exposed to this).",
        "- Times are medians in ms; `x` columns are the time of that implementation over the C++ path's "
        "(higher = the C++ path is faster). `bound` is the memory-traffic bound of the forward: bytes read "
        "and written per element times N over the copy bandwidth (of the row's thread count); `cpp/bound` "
        "is how far the C++ forward is from it.",
        "- Inputs: per-element, except a camera / homography / affine map shared by all N points. "
        "`compile` is `torch.compile(dynamic=True)` of the plain torch-path math (four target ops, float32). "
        "`vmap(jacrev)` is `torch.func.vmap(torch.func.jacrev(f))` of the plain torch formula of the op "
        "(`REGISTRY[name].value`); `vmap(jacrev) kornia` of kornia's function, one element at a time.",
        "",
    ]
    lines += _targets(rows, refine_targets)
    lines += ["", *_thread_table(rows)]
    lines += ["", "## All measurements", ""]
    header = (
        "| op | dtype | N | threads | load | others | fwd cpp | fwd torch | fwd kornia | fwd compile | bound "
        "| cpp/bound | f+b cpp | f+b torch | f+b kornia | f+b compile | jac cpp | jac out= | jac torch "
        "| vmap(jacrev) | vmap(jacrev) kornia |"
    )
    lines += [header, "|" + "---|" * (header.count("|") - 1)]
    for r in rows:
        f, b, j = r["forward"], r["forward+backward"], r["jacobians"]
        lines.append(
            f"| {r['op']} | {r['dtype']} | {r['N']:.0e} | {r['threads']} | {r['load']:.1f} "
            f"| {_cores(r['others'])}{'*' if _busy(r) else ''} | {_ms(f['cpp'])} "
            f"| {_ratio(f['torch'], f['cpp'])} | {_peer_cell(r, 'forward', 'kornia')} "
            f"| {_ratio(f['compile'], f['cpp'])} | {_ms(f['bound'])} | {f['cpp'] / f['bound']:.1f} | {_ms(b['cpp'])} "
            f"| {_ratio(b['torch'], b['cpp'])} | {_peer_cell(r, 'forward+backward', 'kornia')} "
            f"| {_ratio(b['compile'], b['cpp'])} | {_ms(j['cpp'])} | {_ms(j.get('cpp_out'))} "
            f"| {_ratio(j['torch'], j['cpp'])} "
            f"| {_ratio(j['vmap_jacrev'], j['cpp'])} | {_peer_cell(r, 'jacobians', 'vmap_jacrev_kornia')} |"
        )
    lines += [
        "",
        "(`fwd cpp`, `f+b cpp`, `jac cpp`, `jac out=`, `bound`: ms; the other columns: ratio to the C++ path. "
        "`jac out=`: the C++ Jacobians written into buffers allocated once, `jacobians.<op>(..., out=...)`.)",
        "",
    ]
    lines += _peer_table(rows)
    failures = [(r, key, why) for r in rows for key, why in r["failures"].items()]
    if failures:
        lines += ["", "Implementations that raised (left out of their cell):", ""]
        lines += [
            f"- {r['op']} {r['dtype']} N={r['N']:.0e} {r['threads']} thread(s), {task}, {impl}: {why}"
            for r, (task, impl), why in failures
        ]
    lines += _agreement_table(rows)
    lines += ["", "![speedups at the largest N, float32](results.png)", ""]
    return "\n".join(lines)


def _agreement_table(rows: list[dict]) -> list[str]:
    """The largest difference of each peer from the C++ path, over the N and thread counts of a dtype."""
    worst: dict[tuple[str, str, str], float | str] = {}
    for r in rows:
        for peer, diff in r["agreement"].items():
            key = (r["op"], peer, r["dtype"])
            old = worst.get(key, 0.0)
            if isinstance(diff, str) or isinstance(old, str):
                worst[key] = diff if isinstance(diff, str) else old
            else:
                worst[key] = max(old, diff)
    if not worst:
        return []
    tol = {str(k).replace("torch.", ""): v for k, v in AGREEMENT_TOL.items()}
    out = [
        "",
        "## Do the peers compute the same thing?",
        "",
        "Largest difference from the C++ path over the N of the table (value and every input's gradient under "
        "the timing's cotangent, relative to the largest magnitude of the C++ result, at least 1); agreement "
        "within " + ", ".join(f"{v:g} in {k}" for k, v in tol.items()) + ".",
        "",
        "| op | peer | dtype | largest difference | agrees |",
        "|---|---|---|---|---|",
    ]
    for (op, peer, dtype), diff in worst.items():
        ok = "raised" if isinstance(diff, str) else ("yes" if diff <= tol[dtype] else "**NO**")
        shown = diff if isinstance(diff, str) else f"{diff:.1e}"
        out.append(f"| {op} | {PEER_LABELS.get(peer, peer)} | {dtype} | {shown} | {ok} |")
    return out


def _peer_table(rows: list[dict]) -> list[str]:
    """The rotation ops against kornia, roma and pypose, forward and forward+backward."""
    out = [
        "## Rotation ops: kornia, roma, pypose",
        "",
        "roma: `rotvec_to_rotmat` then the matrix product; roma quat: `quat_action(rotvec_to_unitquat(omega), v)`; "
        "pypose: `pp.so3(omega).Exp().Act(v)` / `.matrix()`; the normalized projection adds t and dehomogenizes "
        "(kornia `convert_points_from_homogeneous`, pypose `pp.homo2cart`, roma a division). Ratios to the C++ "
        "path; `-`: the library is missing (see above).",
        "",
        "| op | dtype | N | threads | fwd cpp | "
        + " | ".join(f"fwd {PEER_LABELS[p]}" for p in PEERS)
        + " | f+b cpp | "
        + " | ".join(f"f+b {PEER_LABELS[p]}" for p in PEERS)
        + " |",
        "|" + "---|" * (6 + 2 * len(PEERS)),
    ]
    for r in rows:
        if r["op"] not in ROTATION_OPS:
            continue
        cells = [_peer_cell(r, "forward", p) for p in PEERS]
        cells += [_ms(r["forward+backward"]["cpp"])]
        cells += [_peer_cell(r, "forward+backward", p) for p in PEERS]
        out.append(
            f"| {r['op']} | {r['dtype']} | {r['N']:.0e} | {r['threads']} | {_ms(r['forward']['cpp'])} | "
            + " | ".join(cells)
            + " |"
        )
    return out


def _thread_table(rows: list[dict]) -> list[str]:
    """1 thread against 2 for the rows measured on both."""
    one = {(r["op"], r["N"], r["dtype"]): r for r in rows if r["threads"] == 1}
    pairs = [
        (r, one[(r["op"], r["N"], r["dtype"])])
        for r in rows
        if r["threads"] != 1 and (r["op"], r["N"], r["dtype"]) in one
    ]
    if not pairs:
        return []
    n = pairs[0][0]["N"]
    out = [
        f"## 1 thread and {THREADS} threads (N = {n:.0e}, float32)",
        "",
        f"C++ path times in ms on {THREADS} and 1 thread(s), and the ratios to it of kornia, the torch path "
        "and vmap(jacrev) on the same thread count.",
        "",
        f"| op | fwd cpp {THREADS}t | fwd cpp 1t | f+b cpp {THREADS}t | f+b cpp 1t | f+b kornia {THREADS}t "
        f"| f+b kornia 1t | f+b torch {THREADS}t | f+b torch 1t | jac cpp {THREADS}t | jac cpp 1t "
        f"| vmap(jacrev) {THREADS}t | vmap(jacrev) 1t |",
        "|" + "---|" * 13,
    ]
    for two, single in pairs:
        cells = [_ms(two["forward"]["cpp"]), _ms(single["forward"]["cpp"])]
        cells += [_ms(two["forward+backward"]["cpp"]), _ms(single["forward+backward"]["cpp"])]
        cells += [_peer_cell(two, "forward+backward", "kornia"), _peer_cell(single, "forward+backward", "kornia")]
        cells += [_ratio(r["forward+backward"]["torch"], r["forward+backward"]["cpp"]) for r in (two, single)]
        cells += [_ms(two["jacobians"]["cpp"]), _ms(single["jacobians"]["cpp"])]
        cells += [_ratio(r["jacobians"]["vmap_jacrev"], r["jacobians"]["cpp"]) for r in (two, single)]
        out.append(f"| {two['op']} | " + " | ".join(cells) + " |")
    return out


def target_rows(rows: list[dict]) -> list[dict]:
    """The op rows of the targets table, at the largest N measured, float32."""
    n = max(r["N"] for r in rows)
    at = {(r["op"], r["threads"]): r for r in rows if r["N"] == n and r["dtype"] == "float32"}
    full = n == max(SIZES)  # the targets are of N = 1e6; a quick run's rows are shown, not judged
    measured = list(dict.fromkeys(r["op"] for r in rows))  # the registry's order, camera models as measured
    out = []
    for name in measured:
        f = at[(name, THREADS)]["forward"]
        r = f["cpp"] / f["bound"]
        out.append(
            target_row(
                f"{name}: forward vs memory-traffic bound ({THREADS} threads)",
                f"<= {FORWARD_TARGET:g}x the bound",
                f"cpp {_ms(f['cpp'])} ms, bound {_ms(f['bound'])} ms",
                r,
                r <= FORWARD_TARGET,
                full,
            )
        )
    for name, goal in KORNIA_TARGETS.items():
        for threads in KORNIA_TARGET_THREADS.get(name, (THREADS, 1)):
            row = at.get((name, threads))
            what = f"{name}: forward+backward vs kornia ({threads} thread{'s' if threads > 1 else ''})"
            if row is None or row["forward+backward"]["kornia"] is None:
                why = peer_missing("kornia") or "not measured"
                out.append(target_row(what, f">= {goal:g}x", why, None, None))
                continue
            b = row["forward+backward"]
            r = b["kornia"] / b["cpp"]
            out.append(
                target_row(
                    what,
                    f">= {goal:g}x",
                    f"kornia {_ms(b['kornia'])} ms, cpp {_ms(b['cpp'])} ms",
                    r,
                    r >= goal,
                    full,
                )
            )
    for name in measured:
        j = at[(name, THREADS)]["jacobians"]
        for impl, of in (("vmap_jacrev", "the plain torch formula"), ("vmap_jacrev_kornia", "kornia's function")):
            if impl == "vmap_jacrev_kornia" and not applies("kornia", name):
                continue
            what = f"{name}: explicit Jacobians vs vmap(jacrev) of {of} ({THREADS} threads)"
            if j.get(impl) is None:
                why = peer_missing("kornia") or "failed (see below)"
                out.append(target_row(what, f">= {JACREV_TARGET:g}x", why, None, None))
                continue
            r = j[impl] / j["cpp"]
            reused = j.get("cpp_out")
            out_note = "" if reused is None else f" (out= {_ms(reused)} ms: {j[impl] / reused:.1f}x)"
            out.append(
                target_row(
                    what,
                    f">= {JACREV_TARGET:g}x",
                    f"vmap(jacrev) {_ms(j[impl])} ms, cpp {_ms(j['cpp'])} ms{out_note}",
                    r,
                    r >= JACREV_TARGET,
                    full,
                )
            )
    return out


def _targets(rows: list[dict], refine_targets: list[dict] | None) -> list[str]:
    n = max(r["N"] for r in rows)
    out = [f"## Targets (ops: N = {n:.0e}, float32)", ""]
    if n < 1_000_000:
        out += [f"**Quick run: the op rows are measured at N = {n:.0e}, not at N = 1e6: not evaluated.**", ""]
    out += ["| what | target | measured | ratio | met |", "|---|---|---|---|---|"]
    table = target_rows(rows) + (refine_targets or [])
    out += [f"| {t['what']} | {t['target']} | {t['measured']} | {t['ratio']} | {t['met']} |" for t in table]
    if refine_targets is None:
        out += ["", "(refinement targets: benchmarks/refine/bench_refine.py did not run)"]
    met = sum(t["met"] == "yes" for t in table)
    out += ["", f"{met} of {len(table)} targets met."]
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(r["N"] for r in rows)
    big = [r for r in rows if r["N"] == n and r["dtype"] == "float32" and r["threads"] == THREADS]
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
    ax.set_title(
        f"N = {n:.0e}, float32, {THREADS} threads: speedup of the C++ path, and C++ forward over the memory bound"
    )
    ax.axhline(1.0, color="black", linewidth=0.5)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run_refine(refine_dir: Path, quick: bool, max_jacrev: int | None = None) -> list[dict] | None:
    """benchmarks/refine/bench_refine.py, its results into refine_dir; its target rows, or None when it did not run."""
    refine = HERE.parent / "refine" / "bench_refine.py"
    if not refine.exists():
        return None
    with tempfile.TemporaryDirectory() as tmp:
        targets = Path(tmp) / "targets.json"
        command = [sys.executable, str(refine), "--output", str(refine_dir / "results_refine.md")]
        command += ["--targets-json", str(targets)] + (["--quick"] if quick else [])
        command += [] if max_jacrev is None else ["--max-jacrev", str(max_jacrev)]
        result = subprocess.run(command, check=False)
        if result.returncode != 0 or not targets.exists():
            print(f"benchmarks/refine/bench_refine.py failed (exit {result.returncode}): its targets show as not run")
            return None
        return json.loads(targets.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="N <= 1e4 and bench_refine.py --quick (B = 100); writes to a temporary folder unless --output-dir",
    )
    parser.add_argument("--ops-only", action="store_true", help="do not run benchmarks/refine/bench_refine.py")
    parser.add_argument(
        "--all-cameras", action="store_true", help=f"every camera model, not only {', '.join(CAMERA_REPRESENTATIVES)}"
    )
    parser.add_argument("--ops", nargs="+", choices=sorted(REGISTRY), help="only these ops (an A/B of a few rows)")
    parser.add_argument("--output-dir", type=Path, help="where results*.md and the plots go (default: benchmarks/ops/)")
    parser.add_argument(
        "--refine-dir",
        type=Path,
        help="where bench_refine.py writes (default: benchmarks/refine/, or beside --output-dir)",
    )
    parser.add_argument(
        "--max-jacrev",
        type=int,
        help="bench_refine.py --max-jacrev: its largest B for the jacrev variant (default 1e3; 13 min at 1e4)",
    )
    args = parser.parse_args()
    if not torch_imgeom.has_cpp_extension():
        raise SystemExit(f"the C++ extension is not built: {torch_imgeom.cpp_extension_error()}")
    output_dir = args.output_dir or (Path(tempfile.mkdtemp(prefix="bench-quick-")) if args.quick else HERE)
    output_dir.mkdir(parents=True, exist_ok=True)
    refine_dir = args.refine_dir or (output_dir.parent / "refine" if args.output_dir else HERE.parent / "refine")
    refine_dir.mkdir(parents=True, exist_ok=True)
    for peer, (module, text) in PEER_STATUS.items():
        print(f"{peer}: {text}" if module is not None else f"{peer} is missing, its columns show '-': {text}")
    load_start = _load_average()
    rows, bandwidth = measure(QUICK_SIZES if args.quick else SIZES, args.all_cameras, args.ops)
    loads = (load_start, _load_average())
    refine_targets = None if args.ops_only else run_refine(refine_dir, args.quick, args.max_jacrev)
    text = write_results(rows, bandwidth, loads, refine_targets, args.quick)
    plot(rows, output_dir / "results.png")
    refine_md = refine_dir / "results_refine.md"
    if refine_md.exists() and not args.ops_only:
        link = os.path.relpath(refine_md, output_dir)
        text += f"\n## Refinement benchmarks\n\nIn [{link}]({link}), written beside `bench_refine.py`.\n"
    (output_dir / "results.md").write_text(text)
    print(f"wrote {output_dir / 'results.md'}")


if __name__ == "__main__":
    main()
