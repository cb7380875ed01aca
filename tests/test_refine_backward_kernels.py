"""refine_pose's implicit backward in C++ (csrc/refine_loops.h: hessian_lanes, pullback_lanes)
against its torch twin (refine/pose.py: _pose_hessian, _pose_pullback), as raw ops: a subset of
the cameras, dropped nan points, float32, threads, opcheck and bad arguments. The twins' agreement
with autograd's double backward, and the gradients' with finite differences, are
tests/test_differentiable_solvers.py's."""

import pytest
import torch

import torch_imgeom
from torch_imgeom.lm import Loss
from torch_imgeom.refine.pose import _LOSS_CODES, _pose_hessian, _pose_pullback

pytestmark = pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")

F64 = torch.float64
LOSSES = ["trivial", "huber", "cauchy"]
SCALE = 0.012


def cameras(B=5, N=11, dtype=F64, seed=0):
    """B cameras of N points near their poses, with weights, a few points dropped (weight 0)
    whose padding is nan, and multipliers and cost cotangents for the pullback."""
    g = torch.Generator().manual_seed(seed)
    pose = torch.cat(
        [0.4 * torch.randn(B, 3, generator=g, dtype=F64), 0.3 * torch.randn(B, 3, generator=g, dtype=F64)], -1
    )
    R = torch_imgeom.angle_axis_to_rotation_matrix(pose[:, :3])
    cam = torch.randn(B, N, 3, generator=g, dtype=F64) + torch.tensor([0.0, 0.0, 5.0], dtype=F64)
    X = ((cam - pose[:, None, 3:]).unsqueeze(-2) @ R[:, None]).squeeze(-2)
    x = cam[..., :2] / cam[..., 2:] + 0.01 * torch.randn(B, N, 2, generator=g, dtype=F64)
    keep = 0.5 + torch.rand(B, N, generator=g, dtype=F64)
    keep[1, :4] = 0.0
    x[1, :2] = torch.nan
    X[1, 2:4] = torch.nan
    keep[3, -1] = 0.0  # in the last, partial block of lanes
    X[3, -1] = torch.nan
    lam = torch.randn(B, 6, generator=g, dtype=F64)
    c_bar = torch.randn(B, generator=g, dtype=F64)
    data = {"pose": pose, "X": X, "x": x, "keep": keep, "lam": lam, "c_bar": c_bar}
    return {k: v.to(dtype) for k, v in data.items()}


def pullback_grads(cpp, d, index, loss, lam=True, c_bar=True):
    """The gradients in X, x, keep and the loss scale of sum_k (-lam_k . g_k + c_bar_k F_k)."""
    live = {name: d[name].clone().requires_grad_(True) for name in ("X", "x", "keep")}
    scale = torch.tensor(SCALE, dtype=d["X"].dtype, requires_grad=True)
    fn = _pose_pullback(live["X"], live["x"], live["keep"], Loss(loss, SCALE), scale, cpp)
    pairs = fn(d["pose"][index], index, d["lam"][index] if lam else None, d["c_bar"][index] if c_bar else None)
    inputs = [*live.values(), scale]
    outputs = [t for t, _ in pairs]
    grads = torch.autograd.grad(outputs, inputs, [c for _, c in pairs], allow_unused=True)
    return [torch.zeros_like(i) if g is None else g for i, g in zip(inputs, grads, strict=True)]


@pytest.mark.parametrize("loss", LOSSES)
@pytest.mark.parametrize("subset", [False, True], ids=["all", "subset"])
def test_cpp_hessian_and_pullback_equal_the_torch_twins(loss, subset):
    d = cameras()
    index = torch.tensor([3, 1, 4]) if subset else torch.arange(5)
    args = (d["X"], d["x"], d["keep"], Loss(loss, SCALE), None)
    for a, b in zip(
        _pose_hessian(*args, True)(d["pose"][index], index),
        _pose_hessian(*args, False)(d["pose"][index], index),
        strict=True,
    ):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max())), (a - b).abs().max()
    for options in ({}, {"lam": False}, {"c_bar": False}):
        cpp, ref = pullback_grads(True, d, index, loss, **options), pullback_grads(False, d, index, loss, **options)
        for name, a, b in zip(("X", "x", "keep", "scale"), cpp, ref, strict=True):
            assert torch.isfinite(a).all(), name
            assert torch.allclose(a, b, rtol=1e-12, atol=1e-12 * (float(b.abs().max()) + 1e-300)), (
                name,
                (a - b).abs().max(),
            )
        dropped = d["keep"] == 0
        assert torch.equal(cpp[1][dropped], torch.zeros_like(cpp[1][dropped]))  # nan padding: exact zeros
        if subset:  # cameras outside index: zero rows
            others = torch.tensor([0, 2])
            assert all(torch.equal(g[others], torch.zeros_like(g[others])) for g in cpp[:3])


@pytest.mark.parametrize("loss", LOSSES)
def test_cpp_backward_in_float32_is_float64_s_to_its_rounding(loss):
    """float32 inputs, sums in double (the lanes): the outputs are the float64 ones evaluated at the
    float32-rounded inputs, to float32's rounding of the outputs. Measured: at most 9e-8 of the largest
    entry (1.5 float32 ulps; Cauchy's scale gradient), 2e-8 to 4e-8 for the rest."""
    d32 = cameras(dtype=torch.float32)
    d64 = {k: v.double() for k, v in d32.items()}
    index = torch.arange(5)
    for d in (d32, d64):
        d["out"] = _pose_hessian(d["X"], d["x"], d["keep"], Loss(loss, SCALE), None, True)(d["pose"], index)
        d["grads"] = pullback_grads(True, d, index, loss)
    for a, b in [*zip(d32["out"], d64["out"], strict=True), *zip(d32["grads"], d64["grads"], strict=True)]:
        assert a.dtype == torch.float32
        if not bool(b.any()):  # the trivial loss's scale: no gradient
            assert not bool(a.any())
            continue
        error = float((a.double() - b).abs().max() / b.abs().max())
        assert error <= 4 * 2.0**-24, error


def test_cpp_backward_is_the_same_on_any_number_of_threads():
    d = cameras(B=64)
    index = torch.arange(64)
    before = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            runs.append(
                [
                    *_pose_hessian(d["X"], d["x"], d["keep"], Loss("huber", SCALE), None, True)(d["pose"], index),
                    *pullback_grads(True, d, index, "huber"),
                ]
            )
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(a, b) for a, b in zip(*runs, strict=True))


def raw_inputs(dtype=F64):
    d = cameras(dtype=dtype)
    index = torch.tensor([4, 0, 2])
    common = (d["pose"][index], index, d["X"], d["x"], d["keep"], _LOSS_CODES["huber"], SCALE)
    return common, (d["lam"][index], d["c_bar"][index])


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_the_backward_ops_pass_opcheck(dtype):
    common, extra = raw_inputs(dtype)
    torch.library.opcheck(torch.ops.torch_imgeom.refine_pose_hessian.default, common)
    torch.library.opcheck(torch.ops.torch_imgeom.refine_pose_pullback.default, (*common, *extra))
    B, N = 3, 5
    options = [50.0, 1e-6, 1e-10, 1e-8, 1e4, 1e16, 1e-32, 1e-3, 1e-6, 1e32]
    X = torch.randn(B, N, 3, dtype=dtype) + torch.tensor([0.0, 0.0, 5.0], dtype=dtype)
    lm_args = (torch.zeros(B, 6, dtype=dtype), X, torch.zeros(B, N, 2, dtype=dtype), torch.ones(B, N, dtype=dtype))
    torch.library.opcheck(
        torch.ops.torch_imgeom.refine_pose_lm.default, (*lm_args, torch.empty(0, dtype=torch.bool), 0, 1.0, options)
    )


def test_the_backward_ops_check_their_arguments():
    (pose, index, X, x, keep, loss, scale), (lam, c_bar) = raw_inputs()
    hessian, pullback = torch.ops.torch_imgeom.refine_pose_hessian, torch.ops.torch_imgeom.refine_pose_pullback
    with pytest.raises(ValueError, match=r"refine_pose_hessian: argument 'index' must hold cameras in \[0, 5\)"):
        hessian(pose, torch.tensor([4, 0, 5]), X, x, keep, loss, scale)
    with pytest.raises(ValueError, match=r"refine_pose_hessian: argument 'index' must hold cameras in \[0, 5\)"):
        hessian(pose, torch.tensor([4, -1, 2]), X, x, keep, loss, scale)
    with pytest.raises(ValueError, match=r"argument 'index' must hold each camera once, got 4 twice"):
        pullback(pose, torch.tensor([4, 4, 2]), X, x, keep, loss, scale, lam, c_bar)
    with pytest.raises(ValueError, match=r"argument 'index' must have shape \(3,\), got \(2,\)"):
        hessian(pose, index[:2], X, x, keep, loss, scale)
    with pytest.raises(ValueError, match=r"argument 'x' must have shape \(5, 11, 2\), got \(5, 10, 2\)"):
        hessian(pose, index, X, x[:, :10], keep, loss, scale)
    with pytest.raises(ValueError, match=r"argument 'pose' must have shape \(K, 6\), got \(3, 5\)"):
        hessian(pose[:, :5], index, X, x, keep, loss, scale)
    with pytest.raises(ValueError, match=r"argument 'lam' must have shape \(3, 6\), got \(2, 6\)"):
        pullback(pose, index, X, x, keep, loss, scale, lam[:2], c_bar)
    with pytest.raises(ValueError, match=r"argument 'cost_bar' must have shape \(3,\)"):
        pullback(pose, index, X, x, keep, loss, scale, lam, c_bar[:1])
    with pytest.raises(ValueError, match=r"'loss' must be 0"):
        hessian(pose, index, X, x, keep, 3, scale)
    with pytest.raises(ValueError, match=r"'loss_scale' must be positive"):
        hessian(pose, index, X, x, keep, loss, 0.0)
    with pytest.raises(TypeError, match=r"share one dtype"):
        hessian(pose, index, X.float(), x, keep, loss, scale)
    with pytest.raises(TypeError, match=r"argument 'index' must be int64, got Int"):
        hessian(pose, index.int(), X, x, keep, loss, scale)
    with pytest.raises(TypeError, match=r"share one dtype"):
        pullback(pose, index, X, x, keep, loss, scale, lam.float(), c_bar)
