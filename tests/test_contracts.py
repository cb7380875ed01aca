"""The promises that are not about derivatives, each generated from the op registry where it can
be: raw ops validate like the public functions, empty inputs are safe, Jacobians are fresh,
structural zeros hold, backends are thread-local, huge and tiny scales are exact, the C++
declarations and series agree with Python, and the package imports no module in a circle."""

from __future__ import annotations

import ast
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import textwrap
import threading

import pytest
import torch
from op_data import CASES, CPP_CASES, F64, sample

import torch_imgeom
from torch_imgeom import _series, jacobians

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torch_imgeom"
needs_cpp = pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")


# --- raw ops validate with the words of the public functions --------------------------------


def _bad_inputs(case):
    """(label, inputs) of every kind of bad call, built from the op's declared arguments."""
    good = list(sample(case, (5,), F64))
    out = []
    for i, arg in enumerate(case.op.args):
        x = good[i]
        tail = x.shape[x.dim() - len(arg.tail) :]
        if arg.tail:
            out.append((f"{arg.name} rank", [*good[:i], torch.ones(tail[:-1], dtype=F64), *good[i + 1 :]]))
            last = arg.tail[-1]
            shared = isinstance(last, str) and any(last in a.tail for a in case.op.args if a is not arg)
            if isinstance(last, int) or shared:  # a lone symbol takes any size
                bigger = (*x.shape[:-1], x.shape[-1] + 1)
                out.append((f"{arg.name} size", [*good[:i], torch.ones(bigger, dtype=F64), *good[i + 1 :]]))
        for symbol in arg.tail:
            least = case.op.min_sizes.get(symbol, 0) if isinstance(symbol, str) else 0
            if least > 0:
                small = (*x.shape[:-1], least - 1)
                out.append((f"{arg.name} min", [*good[:i], torch.ones(small, dtype=F64), *good[i + 1 :]]))
        out.append((f"{arg.name} int", [*good[:i], x.to(torch.int64), *good[i + 1 :]]))
        if i > 0:
            out.append((f"{arg.name} dtype", [*good[:i], x.float(), *good[i + 1 :]]))
            other = sample(case, [(3,) if j == i else (5,) for j in range(case.arity)], F64)
            out.append((f"{arg.name} batch", list(other)))
    return out


def _raise(fn, inputs):
    with pytest.raises((ValueError, TypeError)) as info:
        fn(*inputs)
    return info.type, str(info.value)


@needs_cpp
@pytest.mark.parametrize("case", CPP_CASES, ids=lambda c: c.name)
def test_raw_ops_reject_bad_inputs_with_the_words_of_the_public_function(case):
    raw = getattr(torch.ops.torch_imgeom, case.name)
    raw_jacobians = getattr(torch.ops.torch_imgeom, f"{case.name}_jacobians")
    for label, inputs in _bad_inputs(case):
        kind, message = _raise(case.fn, inputs)
        assert _raise(raw, inputs) == (kind, message), label
        raw_kind, raw_message = _raise(raw_jacobians, inputs)
        assert (raw_kind, raw_message.replace(f"{case.name}_jacobians:", f"{case.name}:")) == (kind, message), label


@needs_cpp
@pytest.mark.parametrize("case", CPP_CASES, ids=lambda c: c.name)
def test_raw_backward_checks_the_gradient_shape_and_the_inputs(case):
    inputs = sample(case, (5,), F64)
    value = case.fn(*inputs)
    backward = getattr(torch.ops.torch_imgeom, f"{case.name}_backward")
    with pytest.raises(ValueError, match=r"_backward: argument 'grad' must have shape"):
        backward(torch.ones(4, *value.shape[1:], dtype=F64), *inputs)
    with pytest.raises(TypeError, match="share one dtype"):
        backward(value.float(), *inputs)
    bad = [torch.ones((), dtype=F64), *list(inputs[1:])]
    if case.op.args[0].tail:
        with pytest.raises(ValueError, match=rf"{case.name}_backward: argument '{case.op.args[0].name}'"):
            backward(value, *bad)


@needs_cpp
def test_raw_ops_reject_what_the_kernels_cannot_run():
    omega = torch.randn(4, 3, dtype=torch.float16)
    with pytest.raises(TypeError, match=r"rotate_angle_axis: the C\+\+ kernel takes float32 or float64, got 'omega'"):
        torch.ops.torch_imgeom.rotate_angle_axis(omega, omega)


_EMPTY = """
import json, sys, torch, torch_imgeom
from torch_imgeom._op import REGISTRY, sample_inputs
ops = torch.ops.torch_imgeom
for name, patterns in json.loads(sys.argv[1]):
    op = REGISTRY[name]
    for batches in patterns:
        inputs = sample_inputs(op, [tuple(b) for b in batches], torch.float64)
        value = getattr(ops, op.name)(*inputs)
        grads = getattr(ops, op.name + "_backward")(torch.ones_like(value), *inputs)
        results = getattr(ops, op.name + "_jacobians")(*inputs)
        with torch_imgeom.use_backend("torch"):
            expected = op.explicit_jacobians(*inputs)
        assert value.shape == expected[0].shape, (name, value.shape, expected[0].shape)
        for a, b in zip(results, expected):
            assert a.shape == b.shape, (name, a.shape, b.shape)
    print("ok", name, flush=True)
"""


def _empty_patterns(arity):
    return [[(0,)] * arity, [(5, 0)] * arity, [()] * (arity - 1) + [(0,)]]


@pytest.fixture(scope="module")
def empty_input_outcomes():
    """Every op's empty batches in one subprocess (once a segfault): a crash there is the failure of
    the op it was running, and the ops after it run in a new subprocess. None: the op passed."""
    pending = [c.name for c in CPP_CASES]
    arity = {c.name: c.arity for c in CPP_CASES}
    outcomes = {}
    while pending:
        jobs = json.dumps([[name, _empty_patterns(arity[name])] for name in pending])
        run = subprocess.run([sys.executable, "-c", _EMPTY, jobs], capture_output=True, text=True, cwd=ROOT)
        passed = [line.split()[1] for line in run.stdout.splitlines() if line.startswith("ok ")]
        assert passed == pending[: len(passed)], (passed, pending)
        outcomes.update(dict.fromkeys(passed))
        pending = pending[len(passed) :]
        if pending:
            outcomes[pending.pop(0)] = f"exit status {run.returncode}: {run.stderr[-2000:]}"
    return outcomes


@needs_cpp
@pytest.mark.parametrize("case", CPP_CASES, ids=lambda c: c.name)
def test_empty_inputs_never_crash_the_raw_ops(case, empty_input_outcomes):
    """Empty batches, in a subprocess so that a crash fails one test only."""
    assert empty_input_outcomes[case.name] is None, empty_input_outcomes[case.name]


@needs_cpp
@pytest.mark.parametrize(
    ("name", "inputs"),
    [
        ("vector_norm", (torch.empty(5, 0, dtype=F64),)),
        (
            "affine_transform",
            (torch.empty(5, 0, 3, dtype=F64), torch.empty(5, 0, dtype=F64), torch.ones(5, 3, dtype=F64)),
        ),
        (
            "affine_transform",
            (torch.empty(5, 2, 0, dtype=F64), torch.ones(5, 2, dtype=F64), torch.empty(5, 0, dtype=F64)),
        ),
    ],
    ids=["norm-n0", "affine-m0", "affine-n0"],
)
def test_zero_sized_vectors_agree_on_both_backends(name, inputs):
    inputs = tuple(x.double() for x in inputs)
    fn = getattr(jacobians, name)
    with torch_imgeom.use_backend("cpp"):
        cpp = fn(*inputs)
    with torch_imgeom.use_backend("torch"):
        ref = fn(*inputs)
    for a, b in zip(cpp, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


# --- explicit Jacobians are fresh, contiguous, writable; and respect grad modes ----------------


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_jacobians_are_fresh_contiguous_and_writable(case):
    inputs = sample(case, [(4,)] + [()] * (case.arity - 1), F64)  # broadcast: the torch path used to expand
    before = [x.clone() for x in inputs]
    results = case.jac(*inputs)
    for r in results:
        assert r.is_contiguous() and all(s != 0 for s in r.stride() if r.numel() > 1), r.stride()
        r.mul_(10.0)  # writable, and no view of an input
    for x, b in zip(inputs, before, strict=True):
        assert torch.equal(x, b), "writing into a Jacobian changed an input"
    again = case.jac(*inputs)
    for r, a in zip(results, again, strict=True):
        torch.testing.assert_close(r, 10.0 * a, rtol=1e-15, atol=0)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_jacobians_under_no_grad_and_inference_mode(case):
    inputs = tuple(x.requires_grad_(True) for x in sample(case, (3,), F64))
    with torch.no_grad():
        assert not any(r.requires_grad for r in case.jac(*inputs))
        assert not case.fn(*inputs).requires_grad
    with torch.inference_mode():
        plain = tuple(x.detach() for x in inputs)
        results = case.jac(*plain)
        assert all(r.is_inference() for r in results)
        assert case.fn(*plain).is_inference()
    assert any(r.requires_grad for r in case.jac(*inputs)[1:])  # some are constant (J_t = I)


# --- structural zeros: 0 whatever the input, the same on both backends -----------------------


def _structural_zeros(case):
    """Entries of each Jacobian that are exactly 0 at every one of several random inputs."""
    masks = None
    for seed in range(4):
        _, *jacs = case.jac(*sample(case, (), F64, seed=seed))
        zero = [j == 0 for j in jacs]
        masks = zero if masks is None else [m & z for m, z in zip(masks, zero, strict=True)]
    return masks


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
@pytest.mark.parametrize("bad", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_structural_zeros_are_zero_for_non_finite_inputs_on_both_backends(case, bad):
    """Every op, the torch path and (where it has one) the C++ kernel: an entry that is 0 at
    random inputs stays 0 with a nan or inf in any argument."""
    with torch_imgeom.use_backend("torch"):
        masks = _structural_zeros(case)
    for i in range(case.arity):
        inputs = list(sample(case, (), F64, seed=9))
        flat = inputs[i].reshape(-1).clone()
        flat[0] = bad
        inputs[i] = flat.reshape(inputs[i].shape)
        results = {}
        for backend in ["torch", "cpp"] if torch_imgeom.has_cpp_extension() and case.op.cpp else ["torch"]:
            with torch_imgeom.use_backend(backend):
                _, *jacs = case.jac(*inputs)
            for mask, j in zip(masks, jacs, strict=True):
                assert torch.all(j[mask] == 0), f"{backend}: a structural zero is {j[mask]}"
            results[backend] = jacs
        if len(results) == 2:
            for a, b in zip(results["torch"], results["cpp"], strict=True):
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-300, equal_nan=True)


def test_the_projective_jacobians_have_their_structural_zeros():
    """Not an empty check: J_P couples each image coordinate to one row of P only."""
    case = next(c for c in CASES if c.name == "project_points")
    masks = _structural_zeros(case)
    assert int(masks[0].sum()) == 8  # (2, 12): the 4 entries of the other row, per image coordinate


# --- backends are thread-local -----------------------------------------------------------------


@needs_cpp
def test_use_backend_is_thread_local():
    omega = torch.randn(4, 3, dtype=F64, requires_grad=True)
    v = torch.randn(4, 3, dtype=F64)
    inside, outside = threading.Event(), threading.Event()
    seen = {}

    def pinned_to_torch():
        with torch_imgeom.use_backend("torch"):
            inside.set()
            outside.wait(10)
            seen["torch thread"] = type(torch_imgeom.rotate_angle_axis(omega, v).grad_fn).__name__

    worker = threading.Thread(target=pinned_to_torch)
    worker.start()
    inside.wait(10)
    seen["main"] = (torch_imgeom.current_backend(), type(torch_imgeom.rotate_angle_axis(omega, v).grad_fn).__name__)
    outside.set()
    worker.join(10)
    assert seen["main"] == ("auto", "RotateAngleAxisCppFunctionBackward")
    assert seen["torch thread"] == "RotateAngleAxisFunctionBackward"


@needs_cpp
def test_ops_from_many_threads_agree():
    """Each thread gets its backend's bits, computed alone on the main thread. (Comparing across the
    backends, as this test once did, is rounding: unseeded inputs failed rtol=1e-14 once in a while.)"""
    gen = torch.Generator().manual_seed(11)
    omega, v = (torch.randn(2000, 3, dtype=F64, generator=gen) for _ in range(2))
    backends = ("cpp", "torch")
    expected = {}
    for backend in backends:
        with torch_imgeom.use_backend(backend):
            expected[backend] = torch_imgeom.rotate_angle_axis(omega, v)
    # the two backends round differently: a few ulps of |v| (1.7e-15 the worst of 20 seeds measured)
    gap = (expected["cpp"] - expected["torch"]).norm(dim=-1) / v.norm(dim=-1)
    assert float(gap.max()) <= 1e-14
    results = [None] * 8

    def work(k):
        with torch_imgeom.use_backend(backends[k % 2]):
            results[k] = torch_imgeom.rotate_angle_axis(omega, v)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k, r in enumerate(results):
        assert torch.equal(r, expected[backends[k % 2]]), f"thread {k} on {backends[k % 2]}"


# --- every finite nonzero scale ------------------------------------------------------------------


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize(
    ("dtype", "scales"),
    [
        (torch.float64, [1e-300, 1e-170, 1e-160, 1e-20, 1e20, 1e160, 1e300]),
        (torch.float32, [2.0**-100, 1e-23, 1e20, 2.0**100]),
    ],
    ids=["float64", "float32"],
)
def test_parameterize_takes_every_finite_nonzero_scale(dtype, scales):
    v_bar = torch.tensor([[0.6, 0.3, -0.7, 0.2], [-0.1, 0.9, 0.4, 0.05], [1.0, 1e-3, 0.0, 0.0]], dtype=F64)
    base = torch_imgeom.parameterize_homogeneous(v_bar.to(dtype))
    _, J = jacobians.parameterize_homogeneous(v_bar.to(dtype))
    for s in scales:
        scaled = (v_bar * s).to(dtype)
        got = torch_imgeom.parameterize_homogeneous(scaled)
        torch.testing.assert_close(got, base, rtol=4 * torch.finfo(dtype).eps, atol=0)
        _, Js = jacobians.parameterize_homogeneous(scaled)
        # v does not depend on the scale, so J scales as 1 / s
        torch.testing.assert_close(Js.double() * s, J.double(), rtol=8 * torch.finfo(dtype).eps, atol=0)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize(("dtype", "big", "small"), [(torch.float64, 1e200, 1e-200), (torch.float32, 3e30, 3e-30)])
def test_vector_norm_neither_overflows_nor_underflows(dtype, big, small):
    for s in (big, small):
        v = torch.tensor([3.0 * s, 4.0 * s], dtype=dtype)
        torch.testing.assert_close(torch_imgeom.vector_norm(v), torch.tensor(5.0 * s, dtype=dtype), rtol=1e-6, atol=0)
        _, J = jacobians.vector_norm(v)
        torch.testing.assert_close(J, torch.tensor([[0.6, 0.8]], dtype=dtype), rtol=1e-6, atol=0)


# --- C++ and Python declare the same ops, with the same series ---------------------------------


@needs_cpp
def test_cpp_declarations_agree_with_the_python_ops():
    declared = {}
    for line in torch.ops.torch_imgeom._signatures():
        name, args, mins = line.split("|")
        declared[name] = (args, mins)
    python = {}
    for case in CPP_CASES:
        op = case.op
        args = ";".join(f"{a.name}:" + ",".join(str(d) for d in a.tail) for a in op.args)
        mins = ",".join(f"{k}:{v}" for k, v in op.min_sizes.items())
        python[op.name] = (args, mins)
    assert declared == python


def test_the_cpp_series_header_is_generated_from_the_python_table():
    assert (ROOT / "csrc" / "imgeom_series.h").read_text() == _series.cpp_header()


def test_the_python_series_are_the_table_s():
    """The generated functions use the table's coefficients: the series value at s = 0.25."""
    s = torch.tensor([0.25], dtype=F64)
    for fn in _series.FUNCTIONS:
        expected = sum(c * 0.25**j for j, c in enumerate(fn.coefficients(_series.SERIES_TERMS[F64])))
        assert getattr(_series, fn.name)(s).item() == pytest.approx(expected, rel=1e-15), fn.name


# --- the package: imports without a circle, the extension's error, torch alone ----------------


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: pathlib.Path, modules: set[str]) -> set[str]:
    """The torch_imgeom modules (dotted names) a module imports at run time.

    Relative imports resolve against the module's package; ``from P import n`` imports the
    module ``P.n`` when there is one, else ``P`` itself. Imports under ``if TYPE_CHECKING:`` are
    for annotations only and never run.
    """
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            node.body = []
    name = _module_name(path)
    package = name if path.stem == "__init__" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                out.add(sub if sub in modules else target)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return {m for m in out if m in modules and m != name}


def test_the_package_import_graph_has_no_cycle():
    paths = sorted(PACKAGE.rglob("*.py"))
    assert any(p.parent != PACKAGE for p in paths)  # the walk reaches the subpackages
    modules = {_module_name(p) for p in paths}
    graph = {_module_name(p): _imports(p, modules) for p in paths}
    state: dict[str, int] = {}

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path, node, nxt]))
            if nxt not in state:
                visit(nxt, [*path, node])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])


def test_the_import_graph_walk_sees_a_cycle_through_a_subpackage(tmp_path, monkeypatch):
    # The check above must be able to fail: a package ``torch_imgeom`` whose ba.adjust imports
    # the top level, which imports ba.adjust.
    fake = tmp_path / "torch_imgeom"
    (fake / "ba").mkdir(parents=True)
    (fake / "__init__.py").write_text("from .ba import adjust\n")
    (fake / "ba" / "__init__.py").write_text("")
    (fake / "ba" / "adjust.py").write_text("from .. import verify\n")
    (fake / "verify.py").write_text("import torch_imgeom\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    with pytest.raises(AssertionError, match=r"import cycle: .*torch_imgeom\.ba\.adjust"):
        test_the_package_import_graph_has_no_cycle()


def test_no_module_imports_another_only_for_its_side_effects():
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        assert "noqa: F401" not in text, f"{path.relative_to(PACKAGE)} imports something it does not use"


def _thp_mode() -> str:
    try:
        text = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except OSError:
        return "unavailable"
    return text.split("[")[1].split("]")[0]


HUGE_PAGES_PROBE = """
import torch, torch_imgeom
from torch_imgeom import jacobians
def huge():
    for line in open('/proc/self/smaps_rollup'):
        if line.startswith('AnonHugePages'):
            return int(line.split()[1])
before = huge()
out = jacobians.project_points(torch.randn(3, 4), torch.randn(1_000_000, 4))  # J_P: 91 MB
print(huge() - before)
"""


@needs_cpp
@pytest.mark.skipif(_thp_mode() != "madvise", reason="the kernel's THP mode is not madvise")
@pytest.mark.parametrize("setting", ["1", "0"])
def test_large_outputs_get_huge_pages_unless_turned_off(setting):
    env = {**os.environ, "TORCH_IMGEOM_HUGEPAGES": setting}
    out = subprocess.run([sys.executable, "-c", HUGE_PAGES_PROBE], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    gained_kb = int(out.stdout.split()[-1])
    if setting == "1":
        assert gained_kb >= 64 * 1024  # most of the 91 + 30 MB interiors
    else:
        assert gained_kb == 0


def test_cpp_extension_error_says_the_file_is_missing(tmp_path):
    copy = tmp_path / "torch_imgeom"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("_C*.so", "__pycache__"))
    code = (
        "import torch_imgeom as t; print(t.has_cpp_extension()); print(t.cpp_extension_error());"
        "print(t.backend_report())"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    loaded, error, report = run.stdout.strip().splitlines()
    assert loaded == "False"
    assert "extension file torch_imgeom/_C*.so is missing" in error and "circular" not in error
    assert report == f"torch (auto, the C++ extension is not loaded: {error})"


@pytest.mark.heavy
def test_verify_runs_with_torch_alone(tmp_path):
    """No numpy, no kornia: the table still runs, kornia's column shows '-'."""
    blocker = tmp_path / "sitecustomize.py"
    blocker.write_text(
        textwrap.dedent(
            """
            import sys
            sys.modules["numpy"] = None
            sys.modules["kornia"] = None
            """
        )
    )
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    args = [sys.executable, "-m", "torch_imgeom.verify", "--backend", "torch", "--op", "rotate_angle_axis"]
    run = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    rows = [line for line in run.stdout.splitlines() if line.startswith("torch ")]
    from torch_imgeom.verify import FAMILY_HEADERS

    kornia_column = -(len(FAMILY_HEADERS) + 2)  # counted from the end: the families, then "ok"
    assert rows and all(line.split()[kornia_column] == "-" for line in rows), rows


def test_docs_point_inside_the_repository():
    for doc in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]:
        text = doc.read_text()
        assert "../shared" not in text, doc.name
        for target in __import__("re").findall(r"\]\(([^)#]+)\)", text):
            if "://" in target:
                continue
            assert (doc.parent / target).resolve().is_relative_to(ROOT), f"{doc.name}: {target}"
            assert (doc.parent / target).exists(), f"{doc.name}: {target} does not exist"
        for target, anchor in __import__("re").findall(r"\]\(([^)#]*\.md)#([^)]+)\)", text):
            headings = (doc.parent / target).read_text().splitlines()
            slugs = {_github_slug(line.lstrip("#")) for line in headings if line.startswith("#")}
            assert anchor in slugs, f"{doc.name}: {target} has no heading #{anchor}"


def _github_slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    kept = "".join(c for c in heading.strip().lower() if c.isalnum() or c in " -_")
    return kept.replace(" ", "-")


# --- the generic copies of the vectorized kernels ----------------------------------------------

_SIMD_RUN = """
import sys, torch, torch_imgeom
from torch_imgeom import jacobians
from torch_imgeom.ba import bundle_adjust_bal, synthetic_problem
from torch_imgeom.refine import refine_pose
g = torch.Generator().manual_seed(3)
out = {}
for dtype in (torch.float32, torch.float64):
    B, N = 7, 41  # N not a multiple of the 4 lanes
    X = torch.randn(B, N, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 6.0], dtype=torch.float64)
    w = 0.3 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    t = 0.2 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    x = torch_imgeom.project_points_normalized(w[:, None], t[:, None], X)
    x = x + 1e-3 * torch.randn(B, N, 2, generator=g, dtype=torch.float64)
    x[:, ::9] += 0.05  # outliers for the robust losses
    keep = torch.rand(B, N, generator=g) > 0.1
    w0 = w + 0.05 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    t0 = t + 0.05 * torch.randn(B, 3, generator=g, dtype=torch.float64)
    for loss in ("trivial", "huber", "cauchy"):
        r = refine_pose(*(v.to(dtype) for v in (w0, t0, X, x)), mask=keep, loss=loss, loss_scale=1e-2)
        out[("refine", str(dtype), loss)] = (r.x, r.final_cost, r.iterations, r.status)
    omega = torch.randn(1000, 3, generator=g, dtype=torch.float64).to(dtype)
    v = torch.randn(1000, 3, generator=g, dtype=torch.float64).to(dtype)
    out[("rotate", str(dtype))] = jacobians.rotate_angle_axis(omega, v)
problem, _ = synthetic_problem(num_cameras=6, num_points=300, seed=4)
result = bundle_adjust_bal(problem, max_iterations=5, fix_intrinsics=True, fixed_cameras=[0])
out[("ba",)] = (result.cameras, result.points, result.final_cost, result.iterations)
torch.save(out, sys.argv[1])
"""


@pytest.mark.heavy
@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="needs the C++ extension")
def test_the_generic_kernels_agree_with_the_avx2_ones(tmp_path):
    """TORCH_IMGEOM_NO_AVX2=1 runs the copies a CPU without AVX2 gets (refine_pose's lanes, the BA
    loops, libm's sin/cos): the same statuses and iteration counts, values within rounding
    (FMA contraction and SLEEF's 1-ulp functions are the only differences)."""
    results = {}
    for setting in ("0", "1"):
        path = tmp_path / f"simd{setting}.pt"
        env = {**os.environ, "TORCH_IMGEOM_NO_AVX2": setting, "TORCH_IMGEOM_BACKEND": "cpp"}
        run = subprocess.run(
            [sys.executable, "-c", _SIMD_RUN, str(path)], capture_output=True, text=True, cwd=ROOT, env=env
        )
        assert run.returncode == 0, run.stderr[-3000:]
        results[setting] = torch.load(path)
    fast, generic = results["0"], results["1"]
    assert fast.keys() == generic.keys()
    for key in fast:
        for a, b in zip(fast[key], generic[key], strict=True):
            a, b = torch.as_tensor(a), torch.as_tensor(b)
            if not a.is_floating_point():
                assert torch.equal(a, b), key
                continue
            tol = 1e-4 if "torch.float32" in key else 1e-9
            torch.testing.assert_close(a, b, rtol=tol, atol=tol * float(b.abs().max()), equal_nan=True, msg=str(key))


# --- the lane loops against one element at a time ------------------------------------------------

_LANES_RUN = """
import sys, torch, torch_imgeom
from torch_imgeom._op import REGISTRY, sample_inputs
ops = torch.ops.torch_imgeom
cases_of = {}
for name, op in REGISTRY.items():
    if not op.cpp:
        continue
    for dtype in (torch.float32, torch.float64):
        # 37 elements: no multiple of any lane count; the first argument also shared by the batch
        # (splat once) and the edge cases, each element cycled through every lane position.
        cases = {"random": sample_inputs(op, (37,), dtype, seed=5)}
        shared = list(sample_inputs(op, (37,), dtype, seed=6))
        shared[0] = shared[0][:1]
        cases["shared"] = tuple(shared)
        # 2 x 4096 + 37 elements: several parallel chunks and backward blocks of the lane loops, a partial last one
        cases["blocks"] = sample_inputs(op, (2 * 4096 + 37,), dtype, seed=7)
        for k, edge in enumerate(op.edges):
            cases["edge%d" % k] = tuple(x.to(dtype).expand(11, *x.shape).contiguous() for x in edge.inputs)
        cases_of[name, dtype] = cases
out = {}
for lanes in (True, False):  # one process runs both: _set_lanes switches at run time
    ops._set_lanes(lanes)
    for (name, dtype), cases in cases_of.items():
        for label, inputs in cases.items():
            value = getattr(ops, name)(*inputs)
            grad = torch.linspace(-1, 1, value.numel(), dtype=dtype).reshape(value.shape)
            grads = getattr(ops, name + "_backward")(grad, *inputs)
            jacs = getattr(ops, name + "_jacobians")(*inputs)
            results = (value, *(grads if isinstance(grads, (tuple, list)) else [grads]), *jacs)
            out[(lanes, name, str(dtype), label)] = results
torch.save(out, sys.argv[1])
"""


@pytest.mark.heavy
@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="needs the C++ extension")
def test_the_lane_loops_agree_with_one_element_at_a_time(tmp_path):
    """_set_lanes(False) (or TORCH_IMGEOM_NO_LANES=1) runs every op one element at a time. Every op's
    value, backward and Jacobian kernels, on random inputs, a shared first argument and the edge
    cases: on the generic copies (TORCH_IMGEOM_NO_AVX2=1: libm's sin and cos in both) the lanes give
    the same bits (the build contracts no multiply-adds); on the AVX2 copies within rounding of
    SLEEF's 1-ulp sin and cos. One process per copy, each running both lane settings."""
    results = {}
    for avx2 in ("0", "1"):
        path = tmp_path / f"avx2{avx2}.pt"
        env = {**os.environ, "TORCH_IMGEOM_NO_LANES": "0", "TORCH_IMGEOM_NO_AVX2": avx2}
        run = subprocess.run(
            [sys.executable, "-c", _LANES_RUN, str(path)], capture_output=True, text=True, cwd=ROOT, env=env
        )
        assert run.returncode == 0, run.stderr[-3000:]
        for (lanes, *key), value in torch.load(path).items():
            results.setdefault(("0" if lanes else "1", avx2), {})[tuple(key)] = value
    assert results["0", "0"].keys() == results["1", "1"].keys()
    assert any(key[2].startswith("edge") for key in results["0", "0"])
    for key, scalar in results["1", "1"].items():
        for a, b in zip(results["0", "1"][key], scalar, strict=True):
            assert torch.equal(a.isnan(), b.isnan()), key
            assert torch.equal(a.nan_to_num(), b.nan_to_num()), f"{key}: generic lanes differ by {(a - b).abs().max()}"
    # the switch took: on the AVX2 copy SLEEF's lanes and libm's scalars differ somewhere (58 of 370 results)
    assert any(
        not torch.equal(a.nan_to_num(), b.nan_to_num())
        for key, scalar in results["1", "0"].items()
        for a, b in zip(results["0", "0"][key], scalar, strict=True)
    )
    for key, scalar in results["1", "0"].items():
        tol = 64 * torch.finfo(scalar[0].dtype).eps
        for a, b in zip(results["0", "0"][key], scalar, strict=True):
            torch.testing.assert_close(
                a, b, rtol=tol, atol=tol * float(b.nan_to_num().abs().max()), equal_nan=True, msg=str(key)
            )


def _at_offset(x: torch.Tensor, offset: int) -> torch.Tensor:
    """x's values in a contiguous view that starts `offset` scalars into a fresh buffer."""
    buffer = torch.full((x.numel() + offset,), float("nan"), dtype=x.dtype)
    moved = buffer[offset:].view(x.shape)
    moved.copy_(x)
    return moved


@needs_cpp
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
@pytest.mark.parametrize("case", CPP_CASES, ids=lambda c: c.name)
def test_the_kernels_read_and_write_memory_at_every_offset_of_a_vector(case, dtype):
    """The lane loops move whole vectors with unaligned loads and stores (load_vector, memcpy):
    inputs, incoming gradients and out= results starting at every scalar offset of a 32-byte vector
    give the bits of the aligned ones (a misaligned aligned-load would fault, a wrong one differ)."""
    ops = torch.ops.torch_imgeom
    inputs = sample(case, [(37,)] * case.arity, dtype)
    value = getattr(ops, case.name)(*inputs)
    grad = torch.linspace(-1, 1, value.numel(), dtype=dtype).reshape(value.shape)
    grads = getattr(ops, f"{case.name}_backward")(grad, *inputs)
    grads = grads if isinstance(grads, (tuple, list)) else [grads]
    jacs = getattr(ops, f"{case.name}_jacobians")(*inputs)
    for offset in range(1, 32 // dtype.itemsize):
        moved = [_at_offset(x, offset) for x in inputs]
        assert all(x.data_ptr() % 32 != 0 for x in moved)
        assert torch.equal(getattr(ops, case.name)(*moved), value), offset
        moved_grads = getattr(ops, f"{case.name}_backward")(_at_offset(grad, offset), *moved)
        moved_grads = moved_grads if isinstance(moved_grads, (tuple, list)) else [moved_grads]
        for a, b in zip(moved_grads, grads, strict=True):
            assert torch.equal(a, b), offset
        for a, b in zip(getattr(ops, f"{case.name}_jacobians")(*moved), jacs, strict=True):
            assert torch.equal(a, b), offset
        out = {n: _at_offset(torch.zeros_like(j), offset) for n, j in zip(case.op.result_names, jacs, strict=True)}
        getattr(ops, f"{case.name}_jacobians_out")(*moved, **out)
        for a, b in zip(out.values(), jacs, strict=True):
            assert torch.equal(a, b), offset


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="needs the C++ extension")
def test_switching_the_lanes_while_kernels_run_on_other_threads():
    """_set_lanes returns the previous setting; a kernel reads it once per call, so flipping it
    while other threads run kernels changes which loop runs, never a result beyond rounding."""
    set_lanes = torch.ops.torch_imgeom._set_lanes
    g = torch.Generator().manual_seed(2)
    omega = torch.randn(20_000, 3, generator=g, dtype=F64)
    v = torch.randn(20_000, 3, generator=g, dtype=F64)
    with torch_imgeom.use_backend("torch"):
        expected = torch_imgeom.rotate_angle_axis(omega, v)
    errors: list[float] = []

    def work():
        for _ in range(20):
            errors.append(float((torch.ops.torch_imgeom.rotate_angle_axis(omega, v) - expected).abs().max()))

    before = set_lanes(True)
    try:
        assert set_lanes(False) is True and set_lanes(True) is False
        threads = [threading.Thread(target=work) for _ in range(3)]
        for t in threads:
            t.start()
        for k in range(200):
            set_lanes(k % 2 == 0)
        for t in threads:
            t.join()
    finally:
        set_lanes(before)
    assert len(errors) == 60 and max(errors) < 1e-13


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="needs the C++ extension")
def test_rows_beyond_a_lane_block_run_one_element_at_a_time():
    """affine_transform with A (5, 7): J_A has 175 entries per element, more than a lane block holds
    (32); the kernels take the one-element loop and agree with the torch path."""
    g = torch.Generator().manual_seed(3)
    A, t, v = (torch.randn(*s, generator=g, dtype=F64) for s in ((9, 5, 7), (9, 5), (9, 7)))
    results = {}
    for backend in ("cpp", "torch"):
        with torch_imgeom.use_backend(backend):
            results[backend] = jacobians.affine_transform(A, t, v)
    for a, b in zip(results["cpp"], results["torch"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-14, atol=1e-14)


def test_the_installed_version_is_the_package_s():
    """setup.py reads torch_imgeom.__version__ (one source of truth: pip show said 0.1.0 beside 0.2.0)."""
    import importlib.metadata
    import pathlib
    import re

    assert importlib.metadata.version("torch_imgeom") == torch_imgeom.__version__
    setup = (pathlib.Path(__file__).resolve().parents[1] / "setup.py").read_text()
    assert "version=_version()" in setup and re.search(r'python_requires=">=3\.11"', setup)


# --- what the comments and docs name exists -----------------------------------------------------


#: the repository's files a path names: a top folder, then a file with an extension (build outputs such as
#: benchmarks/ba/ceres_bal have none, and are named as make targets)
_NAMED_PATH = re.compile(
    r"(?<![\w./-])((?:benchmarks|csrc|docs|examples|tests|torch_imgeom)/[\w./-]*\w\.(?:py|md|cc|h|cpp|png|json|csv))\b"
)
#: paths in other projects' trees, named as theirs
_OTHER_PROJECTS = {"examples/snavely_reprojection_error.h"}  # Ceres's, in benchmarks/ba/ceres_bal.cc


def _project_texts() -> list:
    sources = [ROOT / "README.md", ROOT / "Makefile", ROOT / "setup.py", ROOT / "pyproject.toml", ROOT / ".ci" / "run"]
    for folder, patterns in (("torch_imgeom", ("*.py",)), ("csrc", ("*.h", "*.cpp")), ("docs", ("*.md",)),
                             ("tests", ("*.py",)), ("benchmarks", ("*.py", "*.md", "*.cc")),
                             ("examples", ("*.py",))):  # fmt: skip
        for pattern in patterns:
            sources += sorted((ROOT / folder).rglob(pattern))
    return sources


def test_every_repository_path_a_comment_or_doc_names_exists():
    """Comments, docs and scripts that name a file of this repository by its path name one that
    exists (benchmarks/ moved into folders by subject: 144 paths were rewritten at once)."""
    named: dict[str, list[str]] = {}
    for path in _project_texts():
        for name in _NAMED_PATH.findall(path.read_text(errors="replace")):
            named.setdefault(name, []).append(str(path.relative_to(ROOT)))
    assert "benchmarks/ba/results_ba.md" in named and "csrc/ba_minimizer.cpp" in named  # the scan reads the files
    missing = {name: where for name, where in named.items() if not (ROOT / name).exists()}
    assert set(missing) == _OTHER_PROJECTS, missing


def test_every_benchmark_script_starts_from_its_folder():
    """Each script under benchmarks/ finds what it imports from its own folder (harness.py, targets.py
    one level up, examples/, the peers) and parses its arguments, --quick included where `make bench`
    passes it: one process runs every script's `--help`."""
    outside = {"ceres_bal_pyceres.py"}  # runs in a throwaway venv with pyceres and without torch (its docstring)
    scripts = sorted(path for path in (ROOT / "benchmarks").glob("*/*.py") if path.name not in outside)
    assert len(scripts) >= 10, scripts
    code = textwrap.dedent(
        """
        import contextlib, io, runpy, sys
        ops_folder, paths = sys.argv[1], sys.argv[2:]
        for path in paths:
            saved = list(sys.path)
            sys.path.insert(0, path.rsplit("/", 1)[0])  # as `python path` puts the script's folder first
            sys.argv = [path, "--help"]
            out = io.StringIO()
            try:
                with contextlib.redirect_stdout(out):
                    runpy.run_path(path, run_name="__main__")
            except SystemExit as stop:
                assert stop.code in (0, None), (path, stop.code)
            print(path, "--quick" in out.getvalue())
            sys.path[:] = saved
        # every registry op reachable as the op benchmarks call it (the camera models' ops are not
        # attributes of torch_imgeom: make bench stopped at project_simple_pinhole once)
        sys.path.insert(0, ops_folder)
        import bench_ops
        from torch_imgeom._op import REGISTRY
        assert all(callable(bench_ops.public(name)) for name in REGISTRY)
        """
    )
    command = [sys.executable, "-c", code, str(ROOT / "benchmarks" / "ops"), *map(str, scripts)]
    run = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    quick = dict(line.rsplit(" ", 1) for line in run.stdout.splitlines())
    assert len(quick) == len(scripts), run.stdout
    makefile = (ROOT / "Makefile").read_text()
    for path, has_quick in quick.items():
        name = str(pathlib.Path(path).relative_to(ROOT))
        if f"$(PY) {name} $(BENCH_QUICK)" in makefile:
            assert has_quick == "True", f"make bench passes --quick to {name}, which does not take it"


def test_every_test_file_a_comment_or_doc_names_exists():
    """Comments and docs that point at a test file point at one that exists (eight once named
    test_ops_generated.py, test_cpp.py, test_series.py and test_compile.py, none of them real)."""
    named: dict[str, list[str]] = {}
    for path in _project_texts():
        for name in re.findall(r"\btest_[a-z0-9_]+\.py\b", path.read_text(errors="replace")):
            named.setdefault(name, []).append(str(path.relative_to(ROOT)))
    assert "test_contracts.py" in named and "test_transforms.py" in named  # the scan reads the files
    missing = {name: where for name, where in named.items() if not (ROOT / "tests" / name).exists()}
    # this test's docstring names the four that once were wrong
    for old in ("test_ops_generated.py", "test_cpp.py", "test_series.py", "test_compile.py"):
        if set(missing.get(old, ())) == {"tests/test_contracts.py"}:
            del missing[old]
    assert not missing, missing
