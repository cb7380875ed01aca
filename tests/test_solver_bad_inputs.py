"""Bad inputs to the solvers get a TypeError/ValueError naming the argument (issue 21's cases)."""

import pytest
import torch

from torch_imgeom.ba import bundle_adjust, bundle_adjust_bal, synthetic_problem
from torch_imgeom.bal import parse_bal
from torch_imgeom.refine import levenberg_marquardt, refine_homography, refine_pose

F64 = torch.float64
B, M = 3, 4


def linear(x):
    """r = x repeated twice minus targets: M = 4 residuals of P = 2 unknowns, non-indexed."""
    targets = torch.arange(B * M, dtype=x.dtype).reshape(B, M)
    J = torch.eye(2, dtype=x.dtype).repeat(2, 1).expand(x.shape[0], M, 2)
    return x.repeat(1, 2) - targets[: x.shape[0]], J


def rows(n):
    def fn(x):
        r, J = linear(x)
        return torch.cat([r, r[:1]])[:n] if n > B else r[:n], torch.cat([J, J[:1]])[:n] if n > B else J[:n]

    return fn


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"residual_fn": rows(B + 1)}, ValueError, r"residuals of shape \(4, 4\), expected \(3, 4\)"),
        ({"residual_fn": rows(B - 1)}, ValueError, r"residuals of shape \(2, 4\), expected \(3, 4\)"),
        ({"update_fn": lambda x, dx: (x + dx)[:, :1]}, ValueError, r"update_fn returned \(3, 1\)"),
        ({"weights": torch.ones(B, M + 1, dtype=F64)}, ValueError, r"'weights' and 'mask' must have shape \(3, 4\)"),
        ({"residual_fn": lambda x: tuple(t.float() for t in linear(x))}, TypeError, r"torch.float32 residuals"),
        ({"residual_fn": lambda x: linear(x)[0]}, TypeError, r"must return a tuple \(r, J\)"),
        ({"x0": torch.zeros(B, 2, dtype=torch.float16)}, TypeError, r"'x0' must be float32 or float64.*float16"),
        ({"x0": torch.zeros(B, 2, dtype=torch.bfloat16)}, TypeError, r"'x0' must be float32 or float64.*bfloat16"),
        ({"loss": "cauchy", "loss_scale": float("inf")}, ValueError, r"'loss_scale' must be a positive finite"),
        ({"loss": "huber", "loss_scale": float("nan")}, ValueError, r"'loss_scale' must be a positive finite"),
        ({"params": torch.zeros(2)}, TypeError, r"'params' must be a sequence of tensors"),
        ({"params": [torch.zeros(2, dtype=torch.int64)]}, TypeError, r"'params\[0\]' must have a real floating"),
    ],
)
def test_levenberg_marquardt_names_what_is_wrong(kwargs, error, match):
    args = {"residual_fn": linear, "x0": torch.zeros(B, 2, dtype=F64), **kwargs}
    with pytest.raises(error, match=match):
        levenberg_marquardt(args.pop("residual_fn"), args.pop("x0"), **args)


def test_the_good_linear_problem_solves():
    result = levenberg_marquardt(linear, torch.zeros(B, 2, dtype=F64))
    assert result.converged.all()


def _pose_args(dtype=F64):
    g = torch.Generator().manual_seed(0)
    X = torch.randn(2, 6, 3, generator=g, dtype=F64) + torch.tensor([0.0, 0.0, 5.0], dtype=F64)
    x = X[..., :2] / X[..., 2:]
    return [t.to(dtype) for t in (torch.zeros(2, 3), torch.zeros(2, 3), X, x)]


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_the_solvers_reject_half_precision_up_front(dtype):
    with pytest.raises(TypeError, match=rf"refine_pose: argument 'omega' must be float32 or float64.*{dtype}"):
        refine_pose(*_pose_args(dtype))
    H = torch.eye(3, dtype=dtype)[None]
    with pytest.raises(TypeError, match=r"refine_homography: argument 'H' must be float32 or float64"):
        refine_homography(H, torch.zeros(1, 4, 2, dtype=dtype), torch.zeros(1, 4, 2, dtype=dtype))
    problem, _ = synthetic_problem(num_cameras=3, num_points=10, seed=0)
    args = [problem.cameras, problem.points, problem.camera_index, problem.point_index, problem.observations]
    for i in (0, 1, 4):
        args[i] = args[i].to(dtype)
    with pytest.raises(TypeError, match=r"bundle_adjust: argument 'cameras' must be float32 or float64"):
        bundle_adjust(*args)


def test_refine_pose_checks_weights_before_using_them():
    with pytest.raises(TypeError, match=r"refine_pose: argument 'weights' must be a torch.Tensor, got list"):
        refine_pose(*_pose_args(), weights=[[1.0] * 6] * 2)


@pytest.mark.parametrize(
    ("fixed", "error", "match"),
    [
        (2, TypeError, r"'fixed_cameras' must be a sequence of indices or a bool mask, got 2"),
        ("0", TypeError, r"'fixed_cameras' must be a sequence of indices"),
        ([0.5], TypeError, r"'fixed_cameras' must hold int indices"),
        (torch.tensor([0.0]), TypeError, r"'fixed_cameras' must be indices or a bool mask, got a torch.float32"),
        (torch.zeros(2, 2, dtype=torch.int64), ValueError, r"'fixed_cameras' must be 1-D"),
        ([7], ValueError, r"'fixed_cameras' has indices outside 0..2"),
    ],
)
def test_bundle_adjust_names_a_bad_fixed_set(fixed, error, match):
    problem, _ = synthetic_problem(num_cameras=3, num_points=10, seed=0)
    with pytest.raises(error, match=match):
        bundle_adjust(
            problem.cameras,
            problem.points,
            problem.camera_index,
            problem.point_index,
            problem.observations,
            fixed_cameras=fixed,
        )


def test_bundle_adjust_bal_wants_a_problem():
    with pytest.raises(TypeError, match=r"'problem' must be a BALProblem, got str \(a path: load it with"):
        bundle_adjust_bal("file.txt")


def test_a_bal_file_cut_inside_its_last_number_is_reported():
    text = "1 1 1\n0 0 1.0000000000000000e+00 2.0000000000000000e+00\n" + "0.0000000000000000e+00 " * 6
    text += "1.0000000000000000e+00 0.0000000000000000e+00 0.0000000000000000e+00\n"
    text += "0.0000000000000000e+00 0.0000000000000000e+00 -1.2345678901234567e+01"
    assert parse_bal(text).points[0, 2] == -12.345678901234567
    assert parse_bal(text + "\n").num_points == 1
    for cut in (1, 2, 4):
        with pytest.raises(ValueError, match=r"truncated: the file does not end with a newline"):
            parse_bal(text[:-cut])
    # Hand-written numbers without a final newline are not judged.
    assert parse_bal("1 1 1\n0 0 -1.5 2.0\n0 0 0 0 0 0 1 0 0\n0 0 -1").num_points == 1
