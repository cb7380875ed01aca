"""The C++ path and the torch path agree: values, gradients, double gradients, Jacobians.

float64 to ~1e-12 and float32 to a few ulps, normwise (largest error over largest
magnitude), on every batch pattern (same batch, broadcast, partially broadcast, empty),
on non-contiguous inputs, and with 1 and 2 threads.
"""

import pytest
import torch
from op_data import CASES_BY_NAME, CPP_CASES, batch_patterns, make_inputs, non_contiguous

import torch_imgeom

pytestmark = pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")

# Normwise relative tolerance: float64 ~1e-12; float32 a few ulps (eps = 1.19e-7).
TOLERANCE = {torch.float64: 1e-12, torch.float32: 8 * torch.finfo(torch.float32).eps}
# The unprojections' float32 second orders: both paths run the same Newton steps, but through the
# fisheye plane their solutions U are 0.5 to 1 ulp apart (libm's sin, cos and atan against torch's
# vectorized ones), and the implicit function's derivatives at two points 1 ulp apart differ by its
# conditioning: measured worst 3.5 eps in the gradients, 11.5 eps in the second orders
# (unproject_opencv_fisheye; the pinhole-kind models agree to the bit). A wrong derivative is off
# by O(1), 2e5 times this.
SECOND_ORDER_FLOAT32_UNPROJECT = 32 * torch.finfo(torch.float32).eps
NAMES = sorted(c.name for c in CPP_CASES)


def assert_close(actual, expected, dtype, what, tolerance=None):
    assert actual.shape == expected.shape, f"{what}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    assert actual.dtype == expected.dtype, what
    if expected.numel() == 0:
        return
    scale = max(expected.abs().max().item(), 1.0)
    error = (actual - expected).abs().max().item()
    tolerance = TOLERANCE[dtype] if tolerance is None else tolerance
    assert error <= tolerance * scale, f"{what}: max error {error:.3e} at scale {scale:.3e}"


def _grads_and_second_order(fn, inputs, seed, probe_dtype=None):
    """Value, first gradients (random cotangent) and second-order gradients of <grads, random>.
    The random tensors are rounded to ``probe_dtype`` (default: the inputs'), so that a float64
    run can take a float32 run's exact probes."""

    def rounded(t, dtype):
        return t.to(probe_dtype or dtype).to(dtype)

    leaves = [x.detach().clone().requires_grad_(True) for x in inputs]
    value = fn(*leaves)
    g = torch.Generator().manual_seed(seed)
    cotangent = rounded(torch.randn(value.shape, generator=g, dtype=torch.float64), value.dtype).requires_grad_(True)
    grads = torch.autograd.grad(value, leaves, cotangent, create_graph=True)
    probes = [rounded(torch.randn(x.shape, generator=g, dtype=torch.float64), x.dtype) for x in leaves]
    second = sum((gr * p).sum() for gr, p in zip(grads, probes, strict=True))
    second_grads = torch.autograd.grad(second, [*leaves, cotangent], allow_unused=True)
    second_grads = [
        torch.zeros_like(x) if s is None else s for s, x in zip(second_grads, [*leaves, cotangent], strict=True)
    ]
    return value.detach(), [gr.detach() for gr in grads], second_grads


def _on(backend, fn, *args):
    with torch_imgeom.use_backend(backend):
        return fn(*args)


def _compare_everything(name, inputs, dtype):
    fn, jac_fn = CASES_BY_NAME[name].fn, CASES_BY_NAME[name].jac
    probe = [x.detach().requires_grad_(True) for x in inputs]
    assert "Cpp" in type(_on("cpp", fn, *probe).grad_fn).__name__, "the cpp backend did not run the C++ kernels"
    assert "Cpp" not in type(_on("torch", fn, *probe).grad_fn).__name__
    cpp = _on("cpp", _grads_and_second_order, fn, inputs, 1)
    ref = _on("torch", _grads_and_second_order, fn, inputs, 1)
    assert_close(cpp[0], ref[0], dtype, f"{name} value")
    if dtype == torch.float32:
        # Both first orders come from the kernels' VJP and its torch twin, which round apart: a
        # gradient of a shared (broadcast) input is a sum whose terms cancel, so two float32
        # paths can differ by more than a few ulps of the sum while being equally accurate. Each
        # is held against float64 on the same inputs and probes: C++ no less accurate than the
        # torch path, to a few ulps. (project_division, shared camera: both 4-5 eps off the
        # float64 gradient's scale, C++ the closer.)
        exact = _on("torch", _grads_and_second_order, fn, [x.double() for x in inputs], 1, dtype)
        solved = name.startswith("unproject_")
        for order in (1, 2):
            for i, (a, b, e) in enumerate(zip(cpp[order], ref[order], exact[order], strict=True)):
                what = f"{name} {'grad' if order == 1 else 'second-order grad'} {i}"
                if e.numel() == 0:
                    continue
                scale = max(e.abs().max().item(), 1.0)
                ours, theirs = ((x.double() - e).abs().max().item() for x in (a, b))
                tolerance = SECOND_ORDER_FLOAT32_UNPROJECT if solved and order == 2 else TOLERANCE[dtype]
                bound = theirs + tolerance * scale
                assert ours <= bound, f"{what}: {ours:.3e} off float64, the torch path {theirs:.3e} (scale {scale:.3e})"
    else:
        for i, (a, b) in enumerate(zip(cpp[1], ref[1], strict=True)):
            assert_close(a, b, dtype, f"{name} grad {i}")
        for i, (a, b) in enumerate(zip(cpp[2], ref[2], strict=True)):
            assert_close(a, b, dtype, f"{name} second-order grad {i}")
    jac_cpp = _on("cpp", jac_fn, *inputs)
    jac_ref = _on("torch", jac_fn, *inputs)
    assert len(jac_cpp) == len(jac_ref)
    for i, (a, b) in enumerate(zip(jac_cpp, jac_ref, strict=True)):
        assert_close(a, b, dtype, f"{name} jacobian output {i}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("name", NAMES)
def test_cpp_matches_torch_on_every_batch_pattern(name, dtype):
    for seed, (pattern, batches) in enumerate(batch_patterns(CASES_BY_NAME[name]).items()):
        inputs = make_inputs(CASES_BY_NAME[name], batches, dtype, seed=seed)
        try:
            _compare_everything(name, inputs, dtype)
        except AssertionError as error:
            raise AssertionError(f"pattern {pattern}: {error}") from None


@pytest.mark.parametrize("name", NAMES)
def test_cpp_matches_torch_on_non_contiguous_inputs(name):
    batches = [(5, 2)] * CASES_BY_NAME[name].arity
    inputs = tuple(non_contiguous(x) for x in make_inputs(CASES_BY_NAME[name], batches, torch.float64, seed=3))
    assert any(not x.is_contiguous() for x in inputs)
    _compare_everything(name, inputs, torch.float64)


@pytest.mark.parametrize("name", NAMES)
def test_cpp_matches_torch_with_threads(name):
    """Batches above the parallel grain, a shared first argument (its gradient reduced), on 1 and 2
    threads against one torch-path reference."""
    k = CASES_BY_NAME[name].arity
    batches = [(20000,)] * k if k == 1 else [(), *[(20000,)] * (k - 1)]
    inputs = make_inputs(CASES_BY_NAME[name], batches, torch.float64, seed=4)
    fn, jac_fn = CASES_BY_NAME[name].fn, CASES_BY_NAME[name].jac
    ref, ref_jacobians = _on("torch", _first_order, fn, inputs), _on("torch", jac_fn, *inputs)
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for i, (a, b) in enumerate(zip(_on("cpp", _first_order, fn, inputs), ref, strict=True)):
                assert_close(a, b, torch.float64, f"{name} output {i}, {threads} threads")
            for i, (a, b) in enumerate(zip(_on("cpp", jac_fn, *inputs), ref_jacobians, strict=True)):
                assert_close(a, b, torch.float64, f"{name} jacobian output {i}, {threads} threads")
    finally:
        torch.set_num_threads(before)


def _first_order(fn, inputs):
    leaves = [x.detach().clone().requires_grad_(True) for x in inputs]
    value = fn(*leaves)
    g = torch.Generator().manual_seed(9)
    cotangent = torch.randn(value.shape, generator=g, dtype=torch.float64).to(value.dtype)
    return [value.detach(), *torch.autograd.grad(value, leaves, cotangent)]


def test_shared_camera_gradient_is_reduced_in_the_kernel():
    """A camera shared by many points gets one (3, 4) gradient, the sum over the points."""
    P, X = make_inputs(CASES_BY_NAME["project_points"], [(), (50000,)], torch.float64, seed=5)
    P.requires_grad_(True)
    with torch_imgeom.use_backend("cpp"):
        (grad_P,) = torch.autograd.grad(torch_imgeom.project_points(P, X).sum(), [P])
    with torch_imgeom.use_backend("torch"):
        (ref,) = torch.autograd.grad(torch_imgeom.project_points(P, X).sum(), [P])
    assert grad_P.shape == (3, 4)
    assert_close(grad_P, ref, torch.float64, "shared camera gradient")


def _torch_vjp(op, grad, inputs):
    grads = op.vjp(grad, (True,) * len(inputs), *inputs)
    return tuple(g.sum_to_size(x.shape) for g, x in zip(grads, inputs, strict=True))


@pytest.mark.parametrize("name", NAMES)
def test_backward_kernel_of_expanded_inputs_keeps_one_gradient_per_element(name):
    """Inputs expanded with stride 0 are read once but still get a gradient per element."""
    op = CASES_BY_NAME[name].op
    one = make_inputs(CASES_BY_NAME[name], [()] * CASES_BY_NAME[name].arity, torch.float64, seed=7)
    expanded = tuple(x.expand(6, *x.shape) for x in one)
    grad_shape = CASES_BY_NAME[name].fn(*expanded).shape
    grad = torch.randn(grad_shape, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    got = getattr(torch.ops.torch_imgeom, f"{name}_backward")(grad, *expanded)
    got = (got,) if isinstance(got, torch.Tensor) else got
    for i, (a, b) in enumerate(zip(got, _torch_vjp(op, grad, expanded), strict=True)):
        assert_close(a, b, torch.float64, f"{name} grad {i}")


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize(
    "batches",
    [[(300, 1), (300, 1), (300, 100)], [(2, 1, 1), (2, 3, 1), (2, 3, 4)], [(4, 1), (), (4, 9)], [(1,), (6, 1), (6, 5)]],
    ids=["pose_refinement", "nested", "shared_t", "shared_omega"],
)
def test_per_camera_jacobians_of_the_normalized_projection(batches, dtype, threads):
    """omega (B, 1, 3) against X (B, N, 3): the Jacobian kernel reads one camera per N points."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        inputs = make_inputs(CASES_BY_NAME["project_points_normalized"], batches, dtype, seed=6)
        jac_fn = CASES_BY_NAME["project_points_normalized"].jac
        cpp, ref = _on("cpp", jac_fn, *inputs), _on("torch", jac_fn, *inputs)
        for i, (a, b) in enumerate(zip(cpp, ref, strict=True)):
            assert_close(a, b, dtype, f"jacobian output {i}")
        # The same as with every input materialized to the full batch.
        shape = torch.broadcast_shapes(*(x.shape for x in inputs))
        full = _on("cpp", jac_fn, *(x.expand(shape).contiguous() for x in inputs))
        for i, (a, b) in enumerate(zip(cpp, full, strict=True)):
            assert torch.equal(a, b), f"jacobian output {i} differs from the materialized inputs"
    finally:
        torch.set_num_threads(before)


def test_streaming_stores_give_the_same_bits():
    """float64 outputs of 16 MB and more leave the lane kernels by non-temporal stores
    (csrc/imgeom_parallel.h's stream_outputs; float32 never streams). For every C++ op on 2 threads
    (chunk boundaries off the lane blocks): the value and the explicit Jacobians, fresh and into
    out= buffers offset by one element (unaligned: ordinary stores), are bit-identical with
    streaming off and on."""
    set_streaming = torch.ops.torch_imgeom._set_streaming
    before_threads, before = torch.get_num_threads(), set_streaming(True)
    try:
        torch.set_num_threads(2)
        for case in CPP_CASES:
            for dtype in (torch.float64,):
                small = make_inputs(case, [(1000,)] * case.arity, dtype, seed=6)

                def tiled(nbytes: int, small=small) -> tuple[torch.Tensor, ...]:
                    """small's rows repeated to a little over 17 MB of results of nbytes per 1000 rows
                    (an odd count: the last lane block partial)."""
                    repeats = -(-(17 << 20) // nbytes) + 1
                    return tuple(x.repeat(repeats, *([1] * (x.dim() - 1)))[:-3] for x in small)

                with torch_imgeom.use_backend("cpp"):
                    jac_bytes = sum(r.numel() for r in case.op.explicit_jacobians(*small)) * small[0].element_size()
                    for_jacobians = tiled(jac_bytes)
                    for_value = tiled(case.op(*small).numel() * small[0].element_size())
                    results = {}
                    for on in (False, True):
                        set_streaming(on)
                        fresh = case.op.explicit_jacobians(*for_jacobians)
                        unaligned = tuple(torch.empty(r.numel() + 1, dtype=dtype)[1:].view(r.shape) for r in fresh)
                        case.op.explicit_jacobians(*for_jacobians, out=unaligned)
                        results[on] = (case.op(*for_value), *fresh, *unaligned)
                        del fresh, unaligned
                for i, (a, b) in enumerate(zip(results[False], results[True], strict=True)):
                    assert torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0)), f"{case.name} {dtype} output {i}"
    finally:
        set_streaming(before)
        torch.set_num_threads(before_threads)
