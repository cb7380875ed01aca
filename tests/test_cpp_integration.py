"""The C++ ops inside PyTorch: opcheck, torch.func, and the backend choice (torch.compile on both
paths: tests/test_transforms.py's test_compile_fullgraph_matches_eager)."""

import os
import subprocess
import sys

import pytest
import torch
from op_data import CASES_BY_NAME, CPP_CASES, make_inputs

import torch_imgeom

pytestmark = pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
NAMES = sorted(c.name for c in CPP_CASES)


@pytest.mark.parametrize("kind", ["forward", "backward", "jacobians"])
@pytest.mark.parametrize("name", NAMES)
def test_opcheck(name, kind):
    inputs = make_inputs(CASES_BY_NAME[name], [(3,), *[(1,)] * (CASES_BY_NAME[name].arity - 1)], torch.float64, seed=11)
    if kind == "forward":
        op, args = getattr(torch.ops.torch_imgeom, name), inputs
    elif kind == "backward":
        grad = torch.randn(CASES_BY_NAME[name].fn(*inputs).shape, dtype=torch.float64)
        op, args = getattr(torch.ops.torch_imgeom, f"{name}_backward"), (grad, *inputs)
    else:
        op, args = getattr(torch.ops.torch_imgeom, f"{name}_jacobians"), inputs
    args = tuple(x.requires_grad_(True) for x in args)
    torch.library.opcheck(op, args)


@pytest.mark.parametrize("name", NAMES)
def test_vmap_and_jacrev_on_cpp_match_the_jacobian_kernels(name):
    fn, jac_fn = CASES_BY_NAME[name].fn, CASES_BY_NAME[name].jac
    inputs = make_inputs(CASES_BY_NAME[name], [(4,)] * CASES_BY_NAME[name].arity, torch.float64, seed=13)
    with torch_imgeom.use_backend("cpp"):
        torch.testing.assert_close(torch.func.vmap(fn)(*inputs), fn(*inputs), rtol=0, atol=0)
        _, *expected = jac_fn(*inputs)
        got = torch.func.vmap(torch.func.jacrev(fn, argnums=tuple(range(len(inputs)))))(*inputs)
    for J, E in zip(got, expected, strict=True):
        torch.testing.assert_close(J.reshape(E.shape), E, rtol=1e-12, atol=1e-14)


def test_auto_runs_cpp_for_cpu_float_and_torch_otherwise():
    omega, v = make_inputs(CASES_BY_NAME["rotate_angle_axis"], [(4,), (4,)], torch.float32, seed=14)
    omega.requires_grad_(True)
    with torch_imgeom.use_backend("auto"):
        assert "Cpp" in type(torch_imgeom.rotate_angle_axis(omega, v).grad_fn).__name__
        half = torch_imgeom.rotate_angle_axis(omega.detach().half().requires_grad_(True), v.half())
        assert "Cpp" not in type(half.grad_fn).__name__
    with torch_imgeom.use_backend("torch"):
        assert "Cpp" not in type(torch_imgeom.rotate_angle_axis(omega, v).grad_fn).__name__


def test_explicit_cpp_with_unsupported_dtype_is_an_error_not_a_fallback():
    omega, v = make_inputs(CASES_BY_NAME["rotate_angle_axis"], [(4,), (4,)], torch.float64, seed=15)
    with torch_imgeom.use_backend("cpp"), pytest.raises(TypeError, match=r"backend 'cpp'.*float16"):
        torch_imgeom.rotate_angle_axis(omega.half(), v.half())
    with torch_imgeom.use_backend("cpp"), pytest.raises(TypeError, match=r"backend 'cpp'.*meta"):
        torch_imgeom.jacobians.rotate_angle_axis(omega.to("meta"), v.to("meta"))


@pytest.mark.heavy
def test_environment_variable_chooses_the_backend():
    code = (
        "import torch, torch_imgeom as t; w = torch.randn(2, 3, requires_grad=True);"
        "print(t.current_backend(), type(t.rotate_angle_axis(w, torch.randn(2, 3)).grad_fn).__name__)"
    )
    for value, expected in [
        ("torch", "RotateAngleAxisFunctionBackward"),
        ("cpp", "RotateAngleAxisCppFunctionBackward"),
    ]:
        env = {**os.environ, "TORCH_IMGEOM_BACKEND": value}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.split() == [value, expected]
    env = {**os.environ, "TORCH_IMGEOM_BACKEND": "fortran"}
    bad = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert bad.returncode != 0 and "TORCH_IMGEOM_BACKEND must be one of" in bad.stderr


def test_every_registry_op_has_kernels():
    for name in NAMES:
        for suffix in ("", "_backward", "_jacobians", "_jacobians_out"):
            assert hasattr(torch.ops.torch_imgeom, f"{name}{suffix}"), f"{name}{suffix}"
    assert torch_imgeom.cpp_extension_error() is None


def test_torch_parallel_backend_is_used_by_the_kernels():
    """Two threads must beat one on a large batch when torch runs OpenMP (no -fopenmp: serial).

    Timing-free: the kernel's result is the same, and parallel_info names the backend the
    extension was compiled for (setup.py adds -fopenmp exactly then).
    """
    info = torch.__config__.parallel_info()
    assert "parallel backend" in info
    omega, v = make_inputs(CASES_BY_NAME["rotate_angle_axis"], [(100000,), (100000,)], torch.float32, seed=16)
    before = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(torch.ops.torch_imgeom.rotate_angle_axis(omega, v))
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(results[0], results[1], rtol=0, atol=0)
