"""``jacobians.<op>(..., out=(value, J_1, ..., J_k))``: the results written into the caller's
tensors, on both backends and through the raw ``<op>_jacobians_out`` op; generated from the op
registry, so a new op is covered without new test code."""

from __future__ import annotations

import threading

import pytest
import torch
from op_data import CASES, CPP_CASES, F64, sample

import torch_imgeom

needs_cpp = pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")


def _buffers(results):
    """Fresh out= tensors like the results, filled with nan (what is not written shows)."""
    return tuple(torch.full_like(r, float("nan")) for r in results)


def _batches(case):
    # per element, and the first argument shared by a batch (a camera over its points)
    return [[(4,)] * case.arity, [()] + [(4,)] * (case.arity - 1)]


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_out_takes_expanded_and_strided_inputs(case):
    """Inputs that are views (expanded with stride 0, a column slice) are read, never mistaken
    for memory the results share."""
    shared = sample(case, [()] * case.arity, F64)
    expanded = tuple(x.expand(5, *x.shape) for x in shared)
    wide = sample(case, [(5,)] * case.arity, F64)
    strided = tuple(torch.cat([x, x], dim=-1)[..., : x.shape[-1]] if x.dim() > 1 else x[::1] for x in wide)
    for inputs in (expanded, strided):
        fresh = case.jac(*inputs)
        got = case.jac(*inputs, out=_buffers(fresh))
        for g, f in zip(got, fresh, strict=True):
            torch.testing.assert_close(g, f, rtol=0, atol=0, equal_nan=True)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_out_gives_the_fresh_results_bit_for_bit_into_the_given_tensors(case, dtype):
    for batches in _batches(case):
        inputs = sample(case, batches, dtype)
        fresh = case.jac(*inputs)
        out = _buffers(fresh)
        pointers = [o.data_ptr() for o in out]
        got = case.jac(*inputs, out=out)
        assert all(g is o for g, o in zip(got, out, strict=True)), "out= returns the given tensors"
        assert [o.data_ptr() for o in out] == pointers
        for g, f in zip(got, fresh, strict=True):
            torch.testing.assert_close(g, f, rtol=0, atol=0, equal_nan=True)
        # reused with other inputs: every entry rewritten, nothing left of the first call
        other = sample(case, batches, dtype, seed=5)
        again = case.jac(*other, out=out)
        for g, f in zip(again, case.jac(*other), strict=True):
            torch.testing.assert_close(g, f, rtol=0, atol=0, equal_nan=True)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_out_rejects_what_it_cannot_write_naming_the_result(case):
    inputs = sample(case, [(3,)] * case.arity, F64)
    fresh = case.jac(*inputs)
    names = case.op.result_names
    for k, name in enumerate(names):
        good = list(_buffers(fresh))

        def call(replacement, good=good, k=k):
            return case.jac(*inputs, out=(*good[:k], replacement, *good[k + 1 :]))

        with pytest.raises(ValueError, match=rf"out '{name}' must have shape"):
            call(torch.empty((*fresh[k].shape[:-1], fresh[k].shape[-1] + 1), dtype=F64))
        with pytest.raises(TypeError, match=rf"out '{name}' must have dtype torch.float64.*got torch.float32"):
            call(fresh[k].float())
        if fresh[k].dim() >= 2 and fresh[k].shape[-1] > 1 and fresh[k].shape[-2] > 1:
            with pytest.raises(ValueError, match=rf"out '{name}' must be contiguous"):
                call(torch.empty(fresh[k].shape[:-2] + fresh[k].shape[-2:][::-1], dtype=F64).transpose(-1, -2))
        other = 1 if k == 0 else 0  # result k and another result in one buffer, both at its start
        buffer = torch.empty(max(fresh[k].numel(), fresh[other].numel()), dtype=F64)
        shared = list(good)
        shared[other] = buffer[: fresh[other].numel()].view(fresh[other].shape)
        shared[k] = buffer[: fresh[k].numel()].view(fresh[k].shape)
        with pytest.raises(ValueError, match=rf"out '{names[max(k, other)]}' shares memory"):
            case.jac(*inputs, out=tuple(shared))
        if fresh[k].shape == inputs[0].shape:
            with pytest.raises(ValueError, match=rf"out '{name}' shares memory"):
                call(inputs[0])  # in place over an input
        with pytest.raises(TypeError, match=rf"out '{name}' must be a tensor"):
            call(fresh[k].tolist())
    with pytest.raises(TypeError, match=rf"out must be a tuple of {len(names)} tensors"):
        case.jac(*inputs, out=_buffers(fresh)[:-1])
    with pytest.raises(TypeError, match="out must be a tuple"):
        case.jac(*inputs, out=_buffers(fresh)[0])


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_out_is_not_differentiable_and_says_so(case):
    inputs = sample(case, [(3,)] * case.arity, F64)
    out = _buffers(case.jac(*inputs))
    tracked = (inputs[0].clone().requires_grad_(True), *inputs[1:])
    with pytest.raises(RuntimeError, match="out= results are not differentiable"):
        case.jac(*tracked, out=out)
    with torch.no_grad():  # nothing to differentiate: allowed
        case.jac(*tracked, out=out)
    for transform in (torch.func.vmap, torch.func.jacrev):
        with pytest.raises(RuntimeError, match="out= results are not differentiable"):
            transform(lambda x: case.jac(x, *inputs[1:], out=out)[0])(inputs[0])
    grad_out = (out[0].clone().requires_grad_(True), *out[1:])
    with pytest.raises(RuntimeError, match="out 'value' requires grad"):
        case.jac(*inputs, out=grad_out)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_out_moves_the_version_counters_as_in_place_writes_do(case):
    """A graph that saved a buffer before out= rewrote it must refuse to backpropagate (it would
    use the new values: a silently wrong gradient); an inference tensor outside inference mode
    cannot be written."""
    inputs = sample(case, [(3,)] * case.arity, F64)
    out = _buffers(case.jac(*inputs))
    weight = torch.ones_like(out[-1], requires_grad=True)
    loss = (weight * out[-1]).sum()  # saves out[-1] for the backward
    versions = [o._version for o in out]
    case.jac(*inputs, out=out)
    assert all(o._version > v for o, v in zip(out, versions, strict=True))
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        loss.backward()
    with torch.inference_mode():
        frozen = _buffers(case.jac(*inputs))
    with pytest.raises(RuntimeError, match="Inplace update to inference tensor outside InferenceMode"):
        case.jac(*inputs, out=frozen)
    with torch.inference_mode():  # inside inference mode they are written
        for g, f in zip(case.jac(*inputs, out=frozen), case.jac(*inputs), strict=True):
            torch.testing.assert_close(g, f, rtol=0, atol=0)


@needs_cpp
@pytest.mark.parametrize("case", CPP_CASES, ids=lambda c: c.name)
def test_raw_out_op_checks_what_it_writes(case):
    """torch.ops.torch_imgeom.<op>_jacobians_out: the C++ kernel's own checks, for callers that
    skip the public function."""
    raw = getattr(torch.ops.torch_imgeom, f"{case.name}_jacobians_out")
    inputs = sample(case, [(3,)] * case.arity, F64)
    fresh = case.jac(*inputs)
    names = case.op.result_names
    out = dict(zip(names, _buffers(fresh), strict=True))
    raw(*inputs, **out)
    for o, f in zip(out.values(), fresh, strict=True):
        torch.testing.assert_close(o, f, rtol=0, atol=0)
    last = names[-1]
    bad = {**out, last: torch.empty(1, dtype=F64)}
    with pytest.raises(ValueError, match=rf"{case.name}_jacobians_out: argument '{last}' must have shape"):
        raw(*inputs, **bad)
    dtype_message = rf"argument '{last}' must have dtype torch.float64 \(the inputs'\), got torch.float32"
    with pytest.raises(TypeError, match=dtype_message):
        raw(*inputs, **{**out, last: out[last].float()})
    with pytest.raises(ValueError, match=rf"argument '{last}' shares memory with another result"):
        _overlap_raw(raw, inputs, out, last)
    if out["value"].shape == inputs[0].shape:
        with pytest.raises(ValueError, match="argument 'value' shares memory with an input"):
            raw(*inputs, **{**out, "value": inputs[0]})
    tracked = (inputs[0].clone().requires_grad_(True), *inputs[1:])
    with pytest.raises(RuntimeError, match="out= results are not differentiable"):
        raw(*tracked, **out)
    with pytest.raises(RuntimeError, match=f"argument '{last}' requires grad; out= results are not differentiable"):
        raw(*inputs, **{**out, last: out[last].clone().requires_grad_(True)})


def _overlap_raw(raw, inputs, out, last):
    """A result viewed from a bigger buffer that also holds the value: overlapping memory."""
    value, result = out["value"], out[last]
    buffer = torch.empty(max(value.numel(), result.numel()), dtype=value.dtype)
    views = {"value": buffer[: value.numel()].view(value.shape), last: buffer[: result.numel()].view(result.shape)}
    raw(*inputs, **{**out, **views})


@needs_cpp
@pytest.mark.parametrize("case", CPP_CASES, ids=lambda c: c.name)
def test_raw_out_op_passes_opcheck(case):
    raw = getattr(torch.ops.torch_imgeom, f"{case.name}_jacobians_out")
    inputs = sample(case, [(3,)] * case.arity, F64)
    out = dict(zip(case.op.result_names, _buffers(case.jac(*inputs)), strict=True))
    torch.library.opcheck(raw, inputs, out)


@needs_cpp
def test_out_from_many_threads_each_into_its_own_buffers():
    case = next(c for c in CPP_CASES if c.name == "rotate_angle_axis")
    inputs = [sample(case, [(2000,)] * case.arity, torch.float32, seed=s) for s in range(6)]
    expected = [case.jac(*x) for x in inputs]
    outs = [_buffers(e) for e in expected]
    errors = []

    def work(k):
        try:
            for _ in range(20):
                case.jac(*inputs[k], out=outs[k])
        except Exception as error:  # reported below
            errors.append(error)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(inputs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for out, exp in zip(outs, expected, strict=True):
        for o, e in zip(out, exp, strict=True):
            torch.testing.assert_close(o, e, rtol=0, atol=0)
