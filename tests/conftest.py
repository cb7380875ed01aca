"""Shared fixtures: backends, dtypes, batch shapes; torch's global generator seeded per test."""

import zlib

import pytest
import torch

import torch_imgeom

BACKENDS = ["torch", *(["cpp"] if torch_imgeom.has_cpp_extension() else [])]
DTYPES = [torch.float32, torch.float64]
BATCH_SHAPES = [(), (1,), (7,), (3, 4, 5)]


@pytest.fixture(autouse=True)
def _seeded_global_rng(request):
    """torch's global generator seeded per test, from its id: a test that draws unseeded inputs sees
    the same ones in every run and under any worker (an unseeded draw once failed a tolerance by chance)."""
    torch.manual_seed(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture(autouse=True)
def _torch_threads_restored():
    """torch's thread count as the test found it: a script's main() run in-process (the examples
    call torch.set_num_threads) once left 1 thread to every later test of its worker, which moved
    a bundle adjustment's bits and failed a tolerance set at 2."""
    before = torch.get_num_threads()
    yield
    if torch.get_num_threads() != before:
        torch.set_num_threads(before)


@pytest.fixture(params=BACKENDS)
def backend(request):
    """Run the test under each available backend (the C++ path when it is built).

    For an op without a C++ kernel 'cpp' would raise (tested on its own); such a test runs
    under 'auto' instead, which is how users run that op.
    """
    name = request.param
    params = getattr(request.node, "callspec", None)
    case = params.params.get("case") if params is not None else None
    op = getattr(case, "op", case)
    if name == "cpp" and op is not None and hasattr(op, "cpp") and not op.cpp:
        name = "auto"
    with torch_imgeom.use_backend(name):
        yield name


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


@pytest.fixture(params=BATCH_SHAPES, ids=lambda s: "batch" + "x".join(map(str, s)))
def batch(request):
    return request.param


# --- an op declared by the tests: torch path only, no kernel -------------------------------
# It proves that a new op is covered by every generated test (tests/op_data.py reads the
# registry at collection time) and that it runs under every backend choice ('auto' and
# 'torch' take the torch path; 'cpp' raises, test_transforms.py checks).


def _weighted_cube(w, x):
    return w * x * x * x


def _weighted_cube_vjp(grad, needs, w, x):
    x2 = x * x
    return (grad * x2 * x if needs[0] else None, 3.0 * grad * w * x2 if needs[1] else None)


def _weighted_cube_jacobians(w, x):
    x2 = x * x
    return w * x2 * x, torch.diag_embed(x2 * x), torch.diag_embed(3.0 * w * x2)


def _sample_weighted_cube(gen, b):
    return torch.randn((*b[0], 3), generator=gen, dtype=torch.float64), torch.randn(
        (*b[1], 3), generator=gen, dtype=torch.float64
    )


from torch_imgeom._checks import Arg  # noqa: E402
from torch_imgeom._op import Op  # noqa: E402

WEIGHTED_CUBE = Op(
    name="weighted_cube",
    args=(Arg("w", ("n",)), Arg("x", ("n",))),
    out=("n",),
    value=_weighted_cube,
    vjp=_weighted_cube_vjp,
    jacobians=_weighted_cube_jacobians,
    reference=lambda w, x: w * x**3,
    sample=_sample_weighted_cube,
    cpp=False,
)


def pytest_collection_modifyitems(config, items):
    """Deselect the 'cpp' run of an op without a C++ kernel: the backend fixture runs it under
    'auto', which takes the torch path again, the 'torch' run's test twice (the unprojections: 18
    ops). That 'cpp' refuses such an op is tested on its own (test_transforms.py).

    Then the heavy tests first (a stable sort): xdist hands tests out in this order, so a 100 s
    test collected last (test_verify.py's table) no longer leaves one worker running alone at the end."""
    keep, dropped = [], []
    for item in items:
        callspec = getattr(item, "callspec", None)
        case = callspec.params.get("case") if callspec is not None else None
        op = getattr(case, "op", case)
        if callspec is not None and callspec.params.get("backend") == "cpp" and getattr(op, "cpp", True) is False:
            dropped.append(item)
        else:
            keep.append(item)
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = keep
    items.sort(key=lambda item: item.get_closest_marker("heavy") is None)
