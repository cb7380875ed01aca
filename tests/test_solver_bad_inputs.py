"""Bad inputs to the solvers get a TypeError/ValueError naming the argument (issue 21's cases)."""

import pathlib

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_imgeom.ba import bundle_adjust, bundle_adjust_bal, synthetic_problem
from torch_imgeom.bal import parse_bal
from torch_imgeom.lm import Status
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


# --- the table: argument class x solver argument -> a clear error naming the argument -------------

_G = torch.Generator().manual_seed(3)
_X = torch.randn(2, 6, 3, generator=_G, dtype=F64) + torch.tensor([0.0, 0.0, 5.0], dtype=F64)
_POSE = {
    "omega": torch.zeros(2, 3, dtype=F64),
    "t": torch.zeros(2, 3, dtype=F64),
    "X": _X,
    "x": _X[..., :2] / _X[..., 2:],
}
_BA, _ = synthetic_problem(num_cameras=3, num_points=10, seed=0)
_BA_ARGS = {
    "cameras": _BA.cameras,
    "points": _BA.points,
    "camera_index": _BA.camera_index,
    "point_index": _BA.point_index,
    "observations": _BA.observations,
}

SOLVERS = {
    "levenberg_marquardt": (
        lambda **a: levenberg_marquardt(**a),
        {"residual_fn": linear, "x0": torch.zeros(B, 2, dtype=F64)},
    ),
    "refine_pose": (lambda **a: refine_pose(**a), _POSE),
    "refine_homography": (
        lambda **a: refine_homography(**a),
        {"H": torch.eye(3, dtype=F64)[None].repeat(2, 1, 1), "x1": _POSE["x"], "x2": _POSE["x"] + 0.01},
    ),
    "bundle_adjust": (lambda **a: bundle_adjust(**a), _BA_ARGS),
    "synthetic_problem": (lambda **a: synthetic_problem(**a), {"num_cameras": 3, "num_points": 5}),
}

# (solver, argument, bad value, error, what the message must say)
TABLE = [
    ("levenberg_marquardt", "residual_fn", 3, TypeError, "'residual_fn' must be callable, got int"),
    ("levenberg_marquardt", "update_fn", "x + dx", TypeError, "'update_fn' must be callable, got str"),
    ("levenberg_marquardt", "indexed", "yes", TypeError, "'indexed' must be a bool"),
    (
        "levenberg_marquardt",
        "x0",
        torch.zeros(B, 0, dtype=F64),
        ValueError,
        r"'x0' must have shape \(B, P\) with P >= 1",
    ),
    ("levenberg_marquardt", "x0", [[0.0, 0.0]], TypeError, "'x0' must be a torch.Tensor, got list"),
    ("levenberg_marquardt", "residual_block_size", True, ValueError, "'residual_block_size' must be a positive int"),
    ("levenberg_marquardt", "chunk_size", True, ValueError, "'chunk_size' must be a positive int or None"),
    ("levenberg_marquardt", "weights", torch.ones(B, M, dtype=torch.int64), TypeError, "'weights' must have a real"),
    ("levenberg_marquardt", "mask", torch.ones(B, M), TypeError, "'mask' must be a torch.bool tensor"),
    ("levenberg_marquardt", "skip", [True] * B, ValueError, "'skip' must be a bool tensor"),
    ("levenberg_marquardt", "max_iterations", 1.5, ValueError, "'max_iterations' must be a nonnegative int"),
    (
        "levenberg_marquardt",
        "function_tolerance",
        float("inf"),
        ValueError,
        "'function_tolerance' must be a nonnegative",
    ),
    ("levenberg_marquardt", "gradient_tolerance", -1e-10, ValueError, "'gradient_tolerance' must be a nonnegative"),
    ("levenberg_marquardt", "min_diagonal", float("nan"), ValueError, "'min_diagonal' must be a positive"),
    ("levenberg_marquardt", "options", {"max_iterations": 3}, TypeError, "'options' must be a SolverOptions"),
    ("refine_pose", "omega", torch.zeros(2, 3, dtype=torch.float16), TypeError, "'omega' must be float32 or float64"),
    ("refine_pose", "t", torch.zeros(3, 3, dtype=F64), ValueError, r"'t' \(3, 3\) must have B = 2 rows"),
    ("refine_pose", "X", _X[:, :, :2], ValueError, r"'X' must have shape \(B, N, 3\)"),
    ("refine_pose", "x", _POSE["x"][:, :5], ValueError, r"'x' must have shape \(2, 6, 2\)"),
    ("refine_pose", "x", _POSE["x"].float(), TypeError, "must share one dtype"),
    ("refine_pose", "mask", torch.ones(2, 5, dtype=torch.bool), ValueError, r"'mask' must have shape \(2, 6\)"),
    ("refine_pose", "weights", torch.ones(2, 6, 1, dtype=F64), ValueError, r"'weights' must have shape \(2, 6\)"),
    ("refine_pose", "loss", "l2", ValueError, "'loss' must be one of"),
    ("refine_pose", "loss_scale", -1.0, ValueError, "'loss_scale' must be a positive finite"),
    ("refine_pose", "chunk_size", 0, ValueError, "'chunk_size' must be a positive int"),
    ("refine_pose", "backward", "adjoint", ValueError, "'backward' must be one of"),
    (
        "refine_pose",
        "camera_params",
        torch.ones(8, dtype=F64),
        ValueError,
        "camera_params and refine_.* need a camera_model",
    ),
    ("refine_pose", "refine_focal_length", True, ValueError, "camera_params and refine_.* need a camera_model"),
    ("refine_pose", "refine_extra_params", 1, TypeError, "'refine_extra_params' must be a bool"),
    ("refine_pose", "camera_model", "OPENCV", ValueError, "camera_model given without camera_params"),
    ("refine_homography", "H", torch.eye(3, dtype=F64), ValueError, r"'H' must have shape \(B, 3, 3\)"),
    ("refine_homography", "x2", torch.zeros(2, 6, 3, dtype=F64), ValueError, r"'x2' must have shape \(2, 6, 2\)"),
    ("refine_homography", "H", torch.eye(3, dtype=torch.bfloat16)[None], TypeError, "'H' must be float32 or float64"),
    ("bundle_adjust", "camera_model", 3, TypeError, "'camera_model' must be one of"),
    ("bundle_adjust", "camera_model", "pinhole", ValueError, "'camera_model' must be one of"),
    ("bundle_adjust", "fix_intrinsics", "no", TypeError, "'fix_intrinsics' must be a bool"),
    ("bundle_adjust", "distributed", 1, TypeError, "'distributed' must be a bool"),
    ("bundle_adjust", "callback", 3, TypeError, "'callback' must be callable"),
    ("bundle_adjust", "solver", "cholmod", ValueError, "'solver' must be one of"),
    ("bundle_adjust", "camera_index", _BA.camera_index.int(), TypeError, "'camera_index' must be an int64 tensor"),
    ("bundle_adjust", "point_index", _BA.point_index + 100, ValueError, "has point_index 1"),
    ("bundle_adjust", "observations", _BA.observations[:-1], ValueError, r"'camera_index' must have shape"),
    ("bundle_adjust", "points", _BA.points.clone().fill_(float("nan")), ValueError, "points row 0 is not finite"),
    ("bundle_adjust", "cameras", _BA.cameras[:, :8], ValueError, r"'cameras' must have shape \(\*, 9\)"),
    ("bundle_adjust", "fixed_cameras", 2, TypeError, "'fixed_cameras' must be a sequence of indices"),
    ("bundle_adjust", "fixed_points", [True, 2], TypeError, "'fixed_points' must hold int indices"),
    ("bundle_adjust", "shared_intrinsics", torch.zeros(3), TypeError, "'shared_intrinsics' must be an int64 tensor"),
    ("bundle_adjust", "shared_intrinsics", torch.zeros(4, dtype=torch.int64), ValueError, r"must have shape \(3,\)"),
    ("bundle_adjust", "fixed_parameters", torch.zeros(3, 9), TypeError, "'fixed_parameters' must be a bool tensor"),
    ("bundle_adjust", "fixed_parameters", torch.zeros(3, 6, dtype=torch.bool), ValueError, r"must have shape \(3, 9\)"),
    ("bundle_adjust", "loss_scale", float("inf"), ValueError, "'loss_scale' must be a positive finite"),
    (
        "bundle_adjust",
        "max_linear_solver_iterations",
        0,
        ValueError,
        "'max_linear_solver_iterations' must be a positive",
    ),
    ("synthetic_problem", "num_cameras", 0, ValueError, "'num_cameras' must be at least 2"),
    ("synthetic_problem", "num_points", 2.5, TypeError, "'num_points' must be an int"),
    ("synthetic_problem", "noise", float("nan"), ValueError, "'noise' must be a finite number"),
    ("synthetic_problem", "views_per_point", (3, 2), ValueError, "'views_per_point' must be"),
    ("synthetic_problem", "dtype", torch.int64, TypeError, "'dtype' must be torch.float32 or torch.float64"),
]


@pytest.mark.parametrize(
    ("solver", "argument", "value", "error", "match"),
    TABLE,
    ids=[f"{s}-{a}-{i}" for i, (s, a, *_rest) in enumerate(TABLE)],
)
def test_every_bad_argument_gets_a_clear_error(solver, argument, value, error, match):
    call, good = SOLVERS[solver]
    with pytest.raises(error, match=match) as raised:
        call(**{**good, argument: value})
    assert str(raised.value).startswith(f"{solver}:"), raised.value  # names the function too


@pytest.mark.parametrize("solver", list(SOLVERS))
def test_the_table_s_good_calls_run(solver):
    call, good = SOLVERS[solver]
    call(**good)


@pytest.mark.parametrize(
    ("loss", "scale", "dtype"),
    [("cauchy", 1e-300, F64), ("cauchy", 1e300, F64), ("huber", 1e-25, torch.float32), ("cauchy", 1e30, torch.float32)],
)
def test_a_loss_scale_whose_square_leaves_the_dtype_is_rejected(loss, scale, dtype):
    with pytest.raises(ValueError, match=rf"'loss_scale' must be within .* for {dtype}"):
        refine_pose(*(t.to(dtype) for t in _POSE.values()), loss=loss, loss_scale=scale)
    # The extremes of the range still solve.
    tiny = torch.finfo(dtype).tiny ** 0.5 * 1.01
    result = refine_pose(*(t.to(dtype) for t in _POSE.values()), loss=loss, loss_scale=tiny)
    assert result.status.ne(int(Status.NUMERICAL_FAILURE)).all()


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_a_non_finite_problem_is_a_numerical_failure_and_leaves_the_batch_alone(bad):
    good = refine_pose(*_POSE.values(), max_iterations=20)
    x = _POSE["x"].clone()
    x[1, 2, 0] = float(bad)
    mixed = refine_pose(_POSE["omega"], _POSE["t"], _POSE["X"], x, max_iterations=20)
    assert int(mixed.status[1]) == Status.NUMERICAL_FAILURE
    assert torch.equal(mixed.x[0], good.x[0]) and int(mixed.status[0]) == int(good.status[0])
    assert torch.equal(mixed.x[1], torch.cat([_POSE["omega"][1], _POSE["t"][1]]))  # left where it started


# --- docs/bad_input.md's table is this file's TABLE -----------------------------------------------

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "bad_input.md"
BEGIN, END = "<!-- table: tests/test_solver_bad_inputs.py -->", "<!-- end of table -->"


def _describe(value):
    if isinstance(value, torch.Tensor):
        return f"tensor {tuple(value.shape)} {str(value.dtype).replace('torch.', '')}"
    if callable(value):
        return "a function"
    return repr(value)


def render_table():
    lines = ["| solver | argument | given | error | the message says |", "|---|---|---|---|---|"]
    for solver, argument, value, error, match in TABLE:
        said = match.replace("\\", "").replace("|", "\\|")
        lines.append(f"| `{solver}` | `{argument}` | {_describe(value)} | {error.__name__} | {said} |")
    return "\n".join(lines)


def test_the_bad_input_doc_lists_the_table():
    text = DOC.read_text()
    table = text[text.index(BEGIN) + len(BEGIN) : text.index(END)].strip()
    assert table == render_table(), "docs/bad_input.md is stale: run python tests/test_solver_bad_inputs.py"


if __name__ == "__main__":
    text = DOC.read_text()
    DOC.write_text(text[: text.index(BEGIN) + len(BEGIN)] + "\n" + render_table() + "\n" + text[text.index(END) :])
    print(f"wrote {DOC}")


# --- hypothesis: random argument classes on refine_pose and levenberg_marquardt --------------------

SHAPES = st.sampled_from(["good", "B+1", "N-1", "k+1", "no batch", "extra dim"])
DTYPES = st.sampled_from([F64, torch.float32, torch.float16, torch.bfloat16, torch.int64, torch.bool])
VALUES = st.sampled_from(["finite", "nan", "inf", "-inf", "huge"])


def _bend(t, shape, dtype, value, which):
    """t with one argument class applied: a shape, a dtype, or a non-finite entry in problem `which`."""
    if shape == "B+1":
        t = torch.cat([t, t[:1]])
    elif shape == "N-1" and t.dim() == 3:
        t = t[:, :-1]
    elif shape == "k+1":
        t = torch.cat([t, t[..., :1]], -1)
    elif shape == "no batch":
        t = t[0]
    elif shape == "extra dim":
        t = t[None]
    if value != "finite" and t.dim() >= 2 and t.shape[0] > which:
        t = t.clone()
        t[which].view(-1)[0] = {"nan": float("nan"), "inf": float("inf"), "-inf": -float("inf"), "huge": 1e300}[value]
    return t.to(dtype)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(name=st.sampled_from(list(_POSE)), shape=SHAPES, dtype=DTYPES, value=VALUES, which=st.integers(0, 1))
def test_refine_pose_under_random_bad_arguments(name, shape, dtype, value, which):
    """Either a TypeError/ValueError that names refine_pose and the argument, or a solve in which only
    the bent problem may fail, and a non-finite problem does fail (NUMERICAL_FAILURE)."""
    args = dict(_POSE)
    args[name] = _bend(args[name], shape, dtype, value, which)
    try:
        result = refine_pose(**args, max_iterations=20)
    except (TypeError, ValueError) as error:
        # It names the bent argument, or the one whose shape it must match.
        assert str(error).startswith("refine_pose:") and any(f"'{n}'" in str(error) for n in _POSE), error
        return
    unchanged_shape = shape == "good" or (shape == "N-1" and name in ("omega", "t"))
    assert unchanged_shape and dtype == F64  # every other class is an error
    clean = refine_pose(**_POSE, max_iterations=20)
    other = 1 - which
    assert torch.equal(result.x[other], clean.x[other])
    if value in ("nan", "inf", "-inf"):
        assert int(result.status[which]) in (Status.NUMERICAL_FAILURE, Status.POINTS_BEHIND_CAMERA)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    rows=st.sampled_from([B - 1, B, B + 1]),
    m=st.sampled_from([M - 1, M, M + 1]),
    p=st.sampled_from([1, 2, 3]),
    dtype=st.sampled_from([F64, torch.float32]),
    indexed=st.booleans(),
)
def test_levenberg_marquardt_under_random_residual_functions(rows, m, p, dtype, indexed):
    """A residual function returning any shape or dtype: a clear error naming it, or the good solve."""

    def residual_fn(x, *_index):
        K = x.shape[0] if indexed else rows
        r = x[:, :1].to(dtype).expand(K, m) if x.shape[0] == K else torch.zeros(K, m, dtype=dtype)
        return r, torch.ones(K, m, p, dtype=dtype)

    good = (indexed or rows == B) and p == 2 and dtype == F64
    try:
        result = levenberg_marquardt(residual_fn, torch.zeros(B, 2, dtype=F64), indexed=indexed, max_iterations=5)
    except (TypeError, ValueError) as error:
        assert not good, error
        assert str(error).startswith("levenberg_marquardt: residual_fn"), error
        return
    assert good and result.status.ne(int(Status.RUNNING)).all()


def test_solver_results_pickle():
    """A result crosses processes (DataLoader workers, multiprocessing): its tensors travel; the
    evaluator behind covariance() may be the user's local function, so it does not."""
    import pickle

    targets = torch.tensor([[1.0, 2.0]], dtype=F64)
    result = levenberg_marquardt(lambda x: (x * x - targets, torch.diag_embed(2 * x)), torch.ones(1, 2, dtype=F64))
    back = pickle.loads(pickle.dumps(result))
    assert torch.equal(back.x, result.x) and torch.equal(back.status, result.status)
    assert torch.isfinite(result.covariance()).all()
    with pytest.raises(RuntimeError, match="covariance: this result holds no way to evaluate its problems"):
        back.covariance()
    pose = pickle.loads(pickle.dumps(refine_pose(**_POSE)))
    assert pose.omega.shape == (2, 3)
    ba = bundle_adjust(**_BA_ARGS, fixed_cameras=[0, 1])
    assert pickle.loads(pickle.dumps(ba)).covariance()[0].shape == ba.covariance()[0].shape
