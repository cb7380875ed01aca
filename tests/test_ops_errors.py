"""Every bad input gets its error, from the op and from its Jacobian function alike.

Shapes: ValueError naming the function, the argument, its shape and the expected shape.
Integer/bool tensors and mixed floating dtypes: TypeError. Mixed devices (the meta
device stands in for a GPU): ValueError naming both devices. Nothing is reshaped.
"""

from __future__ import annotations

import re

import pytest
import torch
from op_data import CASES, CASES_BY_NAME, MULTI_INPUT, sample

F64 = torch.float64


def _shape_str(shape) -> str:
    shape = tuple(shape)
    return "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"


def _entry_points(case):
    return [pytest.param(case.fn, id="op"), pytest.param(case.jac, id="jacobians")]


def _wrong_shape_params():
    out = []
    for case in CASES:
        names = case.arg_names
        for i, arg in enumerate(case.op.args):
            tail = arg.tail
            if not tail or any(isinstance(d, str) for d in tail):
                continue  # sinc takes any shape; variable sizes: see the test below
            bad = [(*tail[:-1],), (*tail[:-1], tail[-1] + 1)]
            if len(tail) == 2 and tail[0] != tail[1]:
                bad.append((tail[1], tail[0]))  # transposed matrix
            if len(tail) == 2:
                bad.append((5, tail[0] * tail[1]))  # flattened matrix: not reshaped for you
            for b in bad:
                out.append(pytest.param(case, i, names[i], b, id=f"{case.name}-{names[i]}-{_shape_str(b)}"))
    return out


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("entry", ["op", "jacobians"])
@pytest.mark.parametrize(("case", "index", "arg", "bad_shape"), _wrong_shape_params())
def test_wrong_rank_or_trailing_size(case, index, arg, bad_shape, entry):
    inputs = list(sample(case, (5,), F64))
    inputs[index] = torch.ones(bad_shape, dtype=F64)
    fn = case.fn if entry == "op" else case.jac
    with pytest.raises(ValueError) as info:
        fn(*inputs)
    msg = str(info.value)
    assert msg.startswith(case.name + ":"), msg
    assert f"'{arg}'" in msg, msg
    assert _shape_str(bad_shape) in msg or str(tuple(bad_shape)) in msg, msg
    assert "must have shape (*," in msg, msg


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize(
    ("name", "arg", "good", "bad", "expected"),
    [
        ("parameterize_homogeneous", "v_bar", None, (5, 1), "n >= 2"),
        ("parameterize_homogeneous", "v_bar", None, (), "(*, n)"),
        ("deparameterize_homogeneous", "v", None, (5, 0), "n-1 >= 1"),
        ("deparameterize_homogeneous", "v", None, (), "(*, n-1)"),
        ("normalize_homogeneous_parameter", "v", None, (5, 0), "m >= 1"),
        ("normalize_homogeneous_parameter", "v", None, (), "(*, m)"),
        ("vector_norm", "v", None, (), "(*, n)"),
        ("affine_transform", "t", 1, (5, 3), "(*, 2) to match A (*, 2, 3)"),
        ("affine_transform", "v", 2, (5, 2), "(*, 3) to match A (*, 2, 3)"),
        ("affine_transform", "A", 0, (6,), "(*, m, n)"),
    ],
)
def test_wrong_shape_of_variable_size_arguments(name, arg, good, bad, expected):
    case = CASES_BY_NAME[name]
    inputs = list(sample(case, (5,), F64))
    inputs[good or 0] = torch.ones(bad, dtype=F64)
    for fn in (case.fn, case.jac):
        with pytest.raises(ValueError) as info:
            fn(*inputs)
        msg = str(info.value)
        assert msg.startswith(name + ":") and f"'{arg}'" in msg and expected in msg, msg
        assert _shape_str(bad) in msg or str(tuple(bad)) in msg, msg


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", MULTI_INPUT, ids=lambda c: c.name)
def test_batch_shapes_that_do_not_broadcast(case):
    names = case.arg_names
    for i in range(case.arity):
        batches = [(4,)] * case.arity
        batches[i] = (3,)
        inputs = sample(case, batches, F64)
        for fn in (case.fn, case.jac):
            with pytest.raises(ValueError) as info:
                fn(*inputs)
            msg = str(info.value)
            assert msg.startswith(case.name + ":") and "do not broadcast" in msg, msg
            assert f"'{names[i]}' (3,)" in msg, msg
            assert all(f"'{n}' (4,)" in msg for j, n in enumerate(names) if j != i), msg


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("bad_dtype", [torch.int64, torch.int32, torch.bool, torch.complex128])
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_non_floating_dtype_is_a_type_error(case, bad_dtype):
    names = case.arg_names
    for i in range(case.arity):
        inputs = list(sample(case, (2,), F64))
        inputs[i] = inputs[i].to(bad_dtype)
        for fn in (case.fn, case.jac):
            with pytest.raises(TypeError, match=re.escape(f"'{names[i]}'") + ".*" + re.escape(str(bad_dtype))):
                fn(*inputs)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_non_tensor_is_a_type_error(case):
    inputs = list(sample(case, (), F64))
    inputs[0] = inputs[0].tolist()
    with pytest.raises(TypeError, match=r"must be a torch\.Tensor"):
        case.fn(*inputs)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", MULTI_INPUT, ids=lambda c: c.name)
def test_mixed_floating_dtypes_are_a_type_error(case):
    names = case.arg_names
    for i in range(1, case.arity):
        for other in (torch.float32, torch.float16):
            inputs = list(sample(case, (2,), F64))
            inputs[i] = inputs[i].to(other)
            for fn in (case.fn, case.jac):
                with pytest.raises(TypeError, match="share one dtype") as info:
                    fn(*inputs)
                msg = str(info.value)
                assert f"'{names[i]}' {other}" in msg and "torch.float64" in msg, msg


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", MULTI_INPUT, ids=lambda c: c.name)
def test_mixed_devices_are_an_error(case):
    names = case.arg_names
    for i in range(case.arity):
        inputs = list(sample(case, (2,), F64))
        inputs[i] = inputs[i].to("meta")
        for fn in (case.fn, case.jac):
            with pytest.raises(ValueError, match="one device") as info:
                fn(*inputs)
            msg = str(info.value)
            assert f"'{names[i]}' on meta" in msg and "cpu" in msg, msg


def _unseen_bad_inputs(case, good):
    """Inputs like ``good`` that the op must reject: the first argument in int64; a fixed trailing
    size one more; batches that do not broadcast (several arguments)."""
    out = [[good[0].to(torch.int64), *good[1:]]]
    for i, arg in enumerate(case.op.args):
        if arg.tail and isinstance(arg.tail[-1], int):
            out.append([*good[:i], torch.ones(*good[i].shape[:-1], good[i].shape[-1] + 1, dtype=F64), *good[i + 1 :]])
            break
    if len(good) > 1:
        out.append([x[:1].expand(3 if i == 0 else 4, *x.shape[1:]).clone() for i, x in enumerate(good)])
    return out


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_kept_validations_are_those_of_the_inputs(case, monkeypatch):
    """Op.validate keeps a valid call's result by its inputs' (shape, dtype, device): a kept
    result equals a fresh one and the caller's copy can be changed; calls it has not seen (a
    wrong dtype, a trailing size one more, batches that do not broadcast) are checked and raise,
    after valid calls and with the store cleared when full."""
    import torch_imgeom._op as op_module
    from torch_imgeom._checks import validate as fresh

    op = case.op
    good = [x[:1].expand(5, *x.shape[1:]).clone() for x in sample(case, (5,), F64)]
    first = op.validate(good)
    assert first == fresh(op.signature, good)
    first[1]["spoiled"] = -1
    assert op.validate(good) == fresh(op.signature, good)
    monkeypatch.setattr(op_module, "_VALIDATED_KEPT", 1)  # every new layout clears the store
    for bad in _unseen_bad_inputs(case, good):
        for _ in range(2):
            with pytest.raises((ValueError, TypeError), match=f"^{case.name}:"):
                op.validate(bad)
            assert op.validate(good) == fresh(op.signature, good)
