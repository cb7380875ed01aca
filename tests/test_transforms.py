"""The transform matrix, generated from the op registry: every op x backend x dtype x
composition of ``torch_imgeom._compositions.COMPOSITIONS`` (grad, vjp, jvp, jacrev, jacfwd,
forward-AD dual numbers, hessian, the four second orders, autograd.grad(create_graph=True)
twice, vmap of grad/jacrev/jacfwd, jvp/jacfwd/jacrev/grad of the explicit Jacobians, and three
third orders) against the same composition of the op's plain-autograd reference.

float64 must agree to 1e-10 normwise (largest error over largest magnitude of the result);
float32 is compared with the float64 reference on the same (rounded) inputs, within
``F32_EPS`` float32 epsilons (measured worst: 7). Then ``torch.compile(fullgraph=True)``:
static and dynamic shapes, with and without inputs that require grad, every op in one graph,
forward and backward, against eager.
"""

from __future__ import annotations

import pytest
import torch
from conftest import BACKENDS, DTYPES
from op_data import CASES, CASES_BY_NAME, CPP_CASES

import torch_imgeom
from torch_imgeom import _compositions as compositions
from torch_imgeom import cameras
from torch_imgeom._op import sample_inputs

F64_TOLERANCE = 1e-10
F32_EPS = 64.0  # in float32 epsilons; the worst measured is 7 (verify's columns print it)

MATRIX = [
    pytest.param(case, backend, dtype, comp, id=f"{case.name}-{backend}-{str(dtype)[6:]}-{comp.name}")
    for case in CASES
    for backend in (BACKENDS if case.op.cpp else ["auto"])
    for dtype in DTYPES
    for comp in compositions.COMPOSITIONS
    if case.op.matrix == "full" or comp.name in compositions.CORE_COMPOSITIONS
]

_REFERENCES: dict[tuple[str, torch.dtype, str], tuple] = {}


def _reference(op, comp, dtype, inputs, probes):
    key = (op.name, dtype, compositions.reference_composition(comp).name)  # shared by equal results
    if key not in _REFERENCES:
        _REFERENCES[key] = compositions.apply_to_reference(op, comp, inputs, probes)
    return _REFERENCES[key]


@pytest.mark.parametrize(("case", "backend", "dtype", "comp"), MATRIX)
def test_composition_matches_the_reference(case, backend, dtype, comp):
    op = case.op
    inputs = sample_inputs(op, (3,), dtype, seed=0)
    probes = compositions.probes_for(op, inputs, seed=1)
    expected = _reference(op, comp, dtype, inputs, probes)
    with torch_imgeom.use_backend(backend):
        got = compositions.apply_to_op(op, comp, inputs, probes)
    assert [g.dtype for g in got] == [dtype] * len(got), f"{comp.name} changed the dtype"
    error = compositions.relative_error(got, expected)
    bound = F64_TOLERANCE if dtype == torch.float64 else F32_EPS * torch.finfo(torch.float32).eps
    assert error <= bound, f"{op.name} {comp.name} on {backend}: relative error {error:.3g} > {bound:.3g}"


ALIASED = [c for c in compositions.COMPOSITIONS if c.reference_as is not None]


@pytest.mark.parametrize("comp", ALIASED, ids=[c.name for c in ALIASED])
@pytest.mark.parametrize("name", ["sinc", "project_points"])
def test_a_composition_computed_as_another_on_the_reference_gives_the_same_tensors(name, comp):
    """reference_as is only a cheaper route to the same result: both run on the reference agree."""
    op = CASES_BY_NAME[name].op
    inputs = tuple(x.double() for x in sample_inputs(op, (2,), torch.float64, seed=5))
    probes = compositions.probes_for(op, inputs, seed=6)
    as_itself = compositions.run(comp, op.reference, compositions.reference_jacobians(op), inputs, probes)
    as_alias = compositions.apply_to_reference(op, comp, inputs, probes)
    assert [t.shape for t in as_itself] == [t.shape for t in as_alias]
    assert compositions.relative_error(as_itself, as_alias) <= 1e-13


def test_the_matrix_covers_every_op_backend_dtype_and_composition(request):
    """The matrix is the full product (the core compositions for an op with matrix="core"),
    including the torch-only op that conftest declares; every camera model family has a full one."""
    collected = {item.name for item in request.session.items if item.name.startswith("test_composition_matches")}
    for case in CASES:
        for backend in BACKENDS if case.op.cpp else ["auto"]:
            for dtype in DTYPES:
                for comp in compositions.COMPOSITIONS:
                    if case.op.matrix == "core" and comp.name not in compositions.CORE_COMPOSITIONS:
                        continue
                    name = f"test_composition_matches_the_reference[{case.name}-{backend}-{str(dtype)[6:]}-{comp.name}]"
                    assert name in collected or not request.session.items[0].name.startswith("test_"), name
    assert "weighted_cube" in {c.name for c in CASES}
    full = {c.name for c in CASES if c.op.matrix == "full"}
    assert {"project_opencv", "unproject_opencv", "project_opencv_fisheye", "unproject_eucm"} <= full


def test_an_op_without_kernel_runs_under_auto_and_refuses_cpp():
    op = next(c.op for c in CASES if c.name == "weighted_cube")
    w, x = sample_inputs(op, (4,), torch.float64)
    with torch_imgeom.use_backend("auto"):
        torch.testing.assert_close(op(w, x), w * x**3, rtol=1e-15, atol=0)
    if torch_imgeom.has_cpp_extension():
        with torch_imgeom.use_backend("cpp"), pytest.raises(RuntimeError, match=r"weighted_cube: backend 'cpp'.*no C"):
            op(w, x)


# --- torch.compile --------------------------------------------------------------------------


#: The camera ops in the one-graph compile test: one (each adds ~55 s of Inductor compile on the
#: torch path). All eight ops of cameras.FULL_MATRIX compiled and matched eager in one graph once
#: (800 s); the rest share their code.
CAMERA_OPS_COMPILED = ("project_opencv",)


def _loss(ops, inputs):
    total = 0
    for op in ops:
        out = op(*inputs[op.name])
        total = total + (out * out).sum()
    return total


@pytest.mark.heavy
@pytest.mark.parametrize("requires_grad", [True, False], ids=["grad", "no_grad"])
@pytest.mark.parametrize("dynamic", [False, True], ids=["static", "dynamic"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_compile_fullgraph_matches_eager(backend, dynamic, requires_grad):
    """Every op with a kernel in one compiled graph (dynamic: at two batch sizes): values and gradients."""
    camera = {m.project_op.name for m in cameras.MODELS.values()} | {
        m.unproject_op.name for m in cameras.MODELS.values()
    }
    ops = (
        [c.op for c in CPP_CASES]
        if backend == "cpp"
        else [c.op for c in CASES if c.op.name not in camera or c.op.name in CAMERA_OPS_COMPILED]
    )
    if backend == "torch" and (dynamic or not requires_grad):
        # The torch path compiles slowly: the full graph runs static with grad, four ops (two of
        # them the rotation and sinc that once broke dynamic shapes together) the rest.
        few = ("rotate_angle_axis", "sinc", "project_points_normalized", "parameterize_homogeneous")
        ops = [op for op in ops if op.name in few]
    torch._dynamo.reset()
    compiled = torch.compile(_loss, fullgraph=True, dynamic=dynamic)
    # Dynamic shapes: one graph for two batches. Static: one batch, since a second batch only
    # compiles the same graph again at other sizes (25 s of the torch path's 50 with grad).
    draws = (((5,), 3), ((7,), 4)) if dynamic else (((5,), 3),)
    with torch_imgeom.use_backend(backend):
        for batch, seed in draws:
            inputs = {op.name: sample_inputs(op, batch, torch.float64, seed=seed) for op in ops}
            leaves = [x.requires_grad_(requires_grad) for v in inputs.values() for x in v]
            eager = _loss(ops, inputs)
            got = compiled(ops, inputs)
            torch.testing.assert_close(got, eager, rtol=1e-12, atol=0)
            if requires_grad:
                for a, b in zip(torch.autograd.grad(got, leaves), torch.autograd.grad(eager, leaves), strict=True):
                    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)


#: Camera ops on the torch path in one graph, below: two projections and a closed-form
#: unprojection. A Newton unprojection traces 24 steps each way there: OPENCV's and FOV's together
#: with their projections took 5 minutes to compile (they pass: FOV's start is found by identity).
CAMERA_OPS_COMPILED_TOGETHER = ("project_opencv", "project_fov", "unproject_eucm")


@pytest.mark.heavy
def test_camera_ops_compile_together_on_the_torch_path_with_dynamic_shapes():
    """Several camera ops in one fullgraph, dynamic-shape graph with backward, on the torch path
    (the one-graph test above compiles one camera op there): AOT's eager backend, against eager.
    Two camera ops in one such graph once failed in Dynamo (a module-level float read by two
    Functions: cameras._eps), and so did every unprojection's backward (Dynamo cannot wrap an Op
    object inside a Function's backward: cameras._solved)."""
    ops = [CASES_BY_NAME[name].op for name in CAMERA_OPS_COMPILED_TOGETHER]
    torch._dynamo.reset()
    compiled = torch.compile(_loss, fullgraph=True, dynamic=True, backend="aot_eager")
    with torch_imgeom.use_backend("torch"):
        for batch, seed in (((5,), 3), ((7,), 4)):
            inputs = {op.name: sample_inputs(op, batch, torch.float64, seed=seed) for op in ops}
            leaves = [x.requires_grad_(True) for v in inputs.values() for x in v]
            got, eager = compiled(ops, inputs), _loss(ops, inputs)
            torch.testing.assert_close(got, eager, rtol=1e-12, atol=0)
            for a, b in zip(torch.autograd.grad(got, leaves), torch.autograd.grad(eager, leaves), strict=True):
                torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)


def _aliased_cases():
    """Every op whose inputs can be one tensor twice (same trailing shape), each pair of them (and all
    three of a three-input op) passed the same tensor: ``rotate_angle_axis(x, x)``."""
    found = []
    for case in CASES:
        shapes = [x.shape for x in sample_inputs(case.op, (5,), torch.float64, seed=3)]
        groups = [(i, j) for i in range(len(shapes)) for j in range(i + 1, len(shapes)) if shapes[i] == shapes[j]]
        if len(shapes) == 3 and len(set(shapes)) == 1:
            groups.append((0, 1, 2))
        found += [(case.op, group) for group in groups]
    # Kept where one tensor for both is a point of the op's domain (a camera's (f, cx, cy) = X is;
    # equirectangular's (w, h) = x has nan pixels), at both batches the test draws.
    return [
        (op, group)
        for op, group in found
        if all(
            bool(torch.isfinite(op.reference(*_aliased_inputs(op, group, batch, seed, False)[0])).all())
            for batch, seed in (((5,), 3), ((7,), 4))
        )
    ]


def _aliased_inputs(op, group, batch, seed, requires_grad):
    """The op's inputs with the inputs of ``group`` all the first one's tensor; the leaves."""
    inputs = [x.requires_grad_(requires_grad) for x in sample_inputs(op, batch, torch.float64, seed=seed)]
    for index in group[1:]:
        inputs[index] = inputs[group[0]]
    leaves = [x for k, x in enumerate(inputs) if k not in group[1:]]
    return inputs, leaves


ALIASED = _aliased_cases()


def _aliased_loss(cases, inputs, reference=False):
    total = 0
    for (op, _), args in zip(cases, inputs, strict=True):
        out = op.reference(*args) if reference else op(*args)
        total = total + (out * out).sum()
    return total


def test_the_aliased_cases_cover_the_ops_that_take_one_tensor_twice():
    names = {op.name for op, _ in ALIASED}
    assert {"rotate_angle_axis", "project_points_normalized", "project_simple_pinhole", "weighted_cube"} <= names
    assert sum(op.name == "project_points_normalized" for op, _ in ALIASED) == 4  # three pairs, all three


@pytest.mark.parametrize("backend", BACKENDS)
def test_compile_with_one_tensor_for_several_inputs(backend):
    """One tensor passed as two (or three) inputs, compiled with fullgraph and dynamic shapes, with
    backward: values and gradients equal eager's, and eager's equal the plain-autograd reference's.
    Dynamo refuses an autograd.Function given one tensor twice (the torch path passes the repeat as a
    view, ``_op._distinct``). AOT's eager backend: aliasing is Dynamo's and AOT autograd's matter, not
    Inductor's (whose code for every op the one-graph compile test above checks); Inductor itself for
    ``rotate_angle_axis(x, x)``, the case reported."""
    torch._dynamo.reset()
    aliased = [c for c in ALIASED if backend == "torch" or c[0].cpp]  # (the test op weighted_cube has no kernel)
    for compiler, cases in (
        ("aot_eager", aliased),
        ("inductor", [c for c in aliased if c[0].name == "rotate_angle_axis"]),
    ):
        compiled = torch.compile(_aliased_loss, fullgraph=True, dynamic=True, backend=compiler)
        with torch_imgeom.use_backend(backend):
            for batch, seed in (((5,), 3), ((7,), 4)):
                drawn = [_aliased_inputs(op, group, batch, seed, True) for op, group in cases]
                inputs = [args for args, _ in drawn]
                leaves = [x for _, group_leaves in drawn for x in group_leaves]
                got = compiled(cases, inputs)
                eager = _aliased_loss(cases, inputs)
                expected = _aliased_loss(cases, inputs, reference=True)
                torch.testing.assert_close(got, eager, rtol=1e-12, atol=0)
                torch.testing.assert_close(eager, expected, rtol=1e-10, atol=0)
                grads = [torch.autograd.grad(value, leaves) for value in (got, eager, expected)]
                for a, b, c in zip(*grads, strict=True):
                    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)
                    torch.testing.assert_close(b, c, rtol=1e-9, atol=1e-12)
