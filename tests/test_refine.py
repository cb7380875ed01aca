"""The batched Levenberg-Marquardt solver, pose and homography refinement."""

import math

import pytest
import torch

import torch_imgeom
from torch_imgeom.refine import (
    Status,
    homography_dlt,
    levenberg_marquardt,
    refine_homography,
    refine_pose,
)

F64 = torch.float64
# Function test off (it stops once the cost is flat to rounding, x then only to ~sqrt(eps)):
# these runs stop on the gradient or step size.
TIGHT = {"function_tolerance": 1e-300, "gradient_tolerance": 1e-14, "parameter_tolerance": 1e-14, "max_iterations": 100}


def pose_problems(B, N, noise=0.0, seed=0, dtype=F64):
    """Random cameras looking at points ~5 units ahead; returns truth, observations, starts."""
    g = torch.Generator().manual_seed(seed)
    omega = 0.3 * torch.randn(B, 3, generator=g, dtype=dtype)
    t = 0.5 * torch.randn(B, 3, generator=g, dtype=dtype)
    camera_points = torch.randn(B, N, 3, generator=g, dtype=dtype) * torch.tensor([1.0, 1.0, 0.5], dtype=dtype)
    camera_points[..., 2] += 5.0
    # World points X with R X + t = camera_points: X = R^T (camera_points - t).
    R = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    X = ((camera_points - t[:, None]).unsqueeze(-2) @ R[:, None]).squeeze(-2)
    x = camera_points[..., :2] / camera_points[..., 2:]
    x = x + noise * torch.randn(x.shape, generator=g, dtype=dtype)
    omega0 = omega + 0.05 * torch.randn(B, 3, generator=g, dtype=dtype)
    t0 = t + 0.1 * torch.randn(B, 3, generator=g, dtype=dtype)
    return omega, t, X, x, omega0, t0


def homography_problems(B, N, noise=0.0, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    H = torch.eye(3, dtype=dtype) + 0.2 * torch.randn(B, 3, 3, generator=g, dtype=dtype)
    H[:, 2, :2] *= 0.2
    x1 = 2.0 * torch.rand(B, N, 2, generator=g, dtype=dtype) - 1.0
    x2 = torch_imgeom.apply_homography(H[:, None], torch.cat([x1, torch.ones(B, N, 1, dtype=dtype)], -1))
    x2 = x2 + noise * torch.randn(x2.shape, generator=g, dtype=dtype)
    return H, x1, x2


def same_up_to_scale(H, G):
    """Distance between homographies normalized to unit norm and a common sign."""
    Hn = H / torch.linalg.matrix_norm(H, keepdim=True)
    Gn = G / torch.linalg.matrix_norm(G, keepdim=True)
    sign = torch.sign((Hn * Gn).sum((-1, -2), keepdim=True))
    return (Hn - sign * Gn).abs().amax()


# --- the generic solver ---------------------------------------------------------------


def rosenbrock(x):
    r = torch.stack([10.0 * (x[:, 1] - x[:, 0] ** 2), 1.0 - x[:, 0]], dim=-1)
    J = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
    J[:, 0, 0] = -20.0 * x[:, 0]
    J[:, 0, 1] = 10.0
    J[:, 1, 0] = -1.0
    return r, J


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_rosenbrock_converges_per_problem(dtype):
    x0 = torch.tensor([[-1.2, 1.0], [0.5, 0.5], [1.0, 1.0], [2.0, -1.0]], dtype=dtype)
    result = levenberg_marquardt(rosenbrock, x0, max_iterations=200)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(result.x, torch.ones_like(x0), atol=tol, rtol=0)
    assert result.converged.all()
    assert result.x.dtype == dtype
    # Already at the minimum: the gradient test holds at x0 and no iteration is taken.
    assert result.status[2] == Status.GRADIENT_TOLERANCE and result.iterations[2] == 0
    assert (result.iterations[[0, 1, 3]] > 1).all()
    torch.testing.assert_close(result.initial_cost, 0.5 * (rosenbrock(x0)[0] ** 2).sum(-1))


def test_max_iterations_status_and_counts():
    # From (-1.2, 1) the first Gauss-Newton-like steps are rejected; it needs ~36 iterations.
    result = levenberg_marquardt(rosenbrock, torch.tensor([[-1.2, 1.0]], dtype=F64), max_iterations=12)
    assert result.status.tolist() == [Status.MAX_ITERATIONS]
    assert result.iterations.tolist() == [12]
    assert result.final_cost < result.initial_cost


def test_costs_never_increase_and_terminated_problems_stop():
    """Each problem's cost is monotone; a problem's x is frozen once its status is set."""
    x0 = torch.tensor([[-1.2, 1.0], [0.9, 0.8]], dtype=F64)
    seen = []

    def recording(x, index):
        seen.append(index.clone())
        return rosenbrock(x)

    result = levenberg_marquardt(recording, x0, indexed=True, max_iterations=200)
    # Problem 1 starts close: it finishes first, and later evaluations leave it out.
    assert result.iterations[1] < result.iterations[0]
    assert seen[-1].tolist() == [0]
    assert sum(1 in s.tolist() for s in seen) == int(result.iterations[1]) + 1
    for k in range(2):
        alone = levenberg_marquardt(rosenbrock, x0[k : k + 1], max_iterations=200)
        assert torch.equal(alone.x[0], result.x[k])
        assert alone.iterations[0] == result.iterations[k]
    assert (result.final_cost <= result.initial_cost).all()


def test_weights_scale_the_cost_and_zero_weight_equals_mask():
    B, M = 3, 10
    g = torch.Generator().manual_seed(1)
    A = torch.randn(B, M, 4, generator=g, dtype=F64)
    b = torch.randn(B, M, generator=g, dtype=F64)

    def linear(x):
        return (A @ x.unsqueeze(-1)).squeeze(-1) - b, A

    x0 = torch.zeros(B, 4, dtype=F64)
    plain = levenberg_marquardt(linear, x0, **TIGHT)
    doubled = levenberg_marquardt(linear, x0, weights=torch.full((B, M), 2.0, dtype=F64), **TIGHT)
    torch.testing.assert_close(doubled.x, plain.x, atol=1e-12, rtol=0)
    torch.testing.assert_close(doubled.final_cost, 4.0 * plain.final_cost, atol=1e-12, rtol=1e-12)
    # Linear least squares: the answer is lstsq's.
    expected = torch.linalg.lstsq(A, b.unsqueeze(-1)).solution.squeeze(-1)
    torch.testing.assert_close(plain.x, expected, atol=1e-10, rtol=0)

    keep = torch.rand(B, M, generator=g) > 0.3
    masked = levenberg_marquardt(linear, x0, mask=keep, **TIGHT)
    zero_weighted = levenberg_marquardt(linear, x0, weights=keep.to(F64), **TIGHT)
    torch.testing.assert_close(masked.x, zero_weighted.x, atol=1e-12, rtol=0)
    for k in range(B):
        sub = torch.linalg.lstsq(A[k, keep[k]], b[k, keep[k]].unsqueeze(-1)).solution.squeeze(-1)
        torch.testing.assert_close(masked.x[k], sub, atol=1e-10, rtol=0)


def test_masked_residuals_may_be_nan():
    """Padding that evaluates to nan must not leak into kept residuals."""

    def fn(x):
        r = torch.stack([x[:, 0] - 1.0, x[:, 1] - 2.0, torch.full_like(x[:, 0], torch.nan)], dim=-1)
        J = torch.zeros(x.shape[0], 3, 2, dtype=x.dtype)
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, 2] = torch.nan
        return r, J

    mask = torch.tensor([[True, True, False]])
    result = levenberg_marquardt(fn, torch.zeros(1, 2, dtype=F64), mask=mask)
    torch.testing.assert_close(result.x, torch.tensor([[1.0, 2.0]], dtype=F64))
    assert result.converged.all()
    unmasked = levenberg_marquardt(fn, torch.zeros(1, 2, dtype=F64))
    assert unmasked.status.tolist() == [Status.NUMERICAL_FAILURE]


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_cost_definition_and_outlier_resistance(loss):
    """Cost is 0.5 sum rho(|r_block|^2) with Ceres's rho; a robust fit ignores gross outliers."""
    g = torch.Generator().manual_seed(2)
    M = 40
    target = torch.randn(1, M, generator=g, dtype=F64) * 0.01 + 3.0
    target[0, :4] += 50.0  # outliers

    def location(x):
        return x.expand(-1, M) - target, torch.ones(1, M, 1, dtype=F64)

    x0 = torch.zeros(1, 1, dtype=F64)
    plain = levenberg_marquardt(location, x0, **TIGHT)
    robust = levenberg_marquardt(location, x0, loss=loss, loss_scale=0.1, max_iterations=200)
    assert abs(float(plain.x) - 3.0) > 4.0
    assert abs(float(robust.x) - 3.0) < 0.05
    s = (robust.x - target) ** 2
    rho = torch.where(s <= 0.01, s, 0.2 * s.sqrt() - 0.01) if loss == "huber" else 0.01 * torch.log1p(s / 0.01)
    torch.testing.assert_close(robust.final_cost, 0.5 * rho.sum(-1), atol=0, rtol=1e-12)


def test_huber_with_a_large_scale_is_least_squares():
    _, _, X, x, omega0, t0 = pose_problems(2, 20, noise=1e-3)
    plain = refine_pose(omega0, t0, X, x, **TIGHT)
    huber = refine_pose(omega0, t0, X, x, loss="huber", loss_scale=10.0, **TIGHT)
    torch.testing.assert_close(huber.x, plain.x, atol=1e-12, rtol=0)


def test_update_fn_is_used():
    calls = []

    def update(x, dx):
        calls.append(1)
        return x + dx

    levenberg_marquardt(rosenbrock, torch.tensor([[-1.2, 1.0]], dtype=F64), update_fn=update)
    assert len(calls) > 0


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"x0": torch.zeros(3, dtype=F64)}, ValueError, r"'x0' must have shape \(B, P\) with P >= 1, got \(3,\)"),
        (
            {"x0": torch.zeros(2, 2, dtype=torch.int64)},
            TypeError,
            r"'x0' must be float32 or float64 \(the solvers' dtypes\), got torch.int64",
        ),
        ({"mask": torch.ones(2, 2)}, TypeError, r"'mask' must be a torch.bool tensor, got torch.float32"),
        ({"mask": torch.ones(3, 2, dtype=torch.bool)}, ValueError, r"'mask' must have shape \(2, M\), got \(3, 2\)"),
        ({"weights": torch.ones(2, 2)}, TypeError, r"must share one dtype"),
        ({"loss": "l1"}, ValueError, r"'loss' must be one of"),
        ({"function_tolerance": -1.0}, ValueError, r"'function_tolerance' must be a nonnegative number"),
        ({"residual_block_size": 3}, ValueError, r"residual_block_size 3 does not divide the number of residuals 2"),
        ({"skip": torch.zeros(2)}, ValueError, r"'skip' must be a bool tensor of shape \(2,\)"),
    ],
)
def test_solver_rejects_bad_arguments(kwargs, error, match):
    args = {"x0": torch.zeros(2, 2, dtype=F64), **kwargs}
    with pytest.raises(error, match=match):
        levenberg_marquardt(rosenbrock, **args)


def test_solver_rejects_bad_residual_shapes():
    def wrong(x):
        return torch.zeros(x.shape[0], 3, dtype=x.dtype), torch.zeros(x.shape[0], 3, 5, dtype=x.dtype)

    with pytest.raises(ValueError, match=r"Jacobian of shape \(2, 3, 5\), expected \(2, 3, 2\)"):
        levenberg_marquardt(wrong, torch.zeros(2, 2, dtype=F64))


# --- poses -----------------------------------------------------------------------------


@pytest.mark.parametrize("backend_name", ["torch", *(["cpp"] if torch_imgeom.has_cpp_extension() else [])])
def test_noise_free_poses_converge_to_ground_truth(backend_name):
    omega, t, X, x, omega0, t0 = pose_problems(16, 30)
    with torch_imgeom.use_backend(backend_name):
        result = refine_pose(omega0, t0, X, x, **TIGHT)
    assert result.converged.all(), result.status_names()
    torch.testing.assert_close(result.omega, omega, atol=1e-10, rtol=0)
    torch.testing.assert_close(result.t, t, atol=1e-10, rtol=0)
    assert (result.final_cost < 1e-20).all()
    assert torch.equal(result.x, torch.cat([result.omega, result.t], -1))


def test_float32_poses():
    omega, t, X, x, omega0, t0 = pose_problems(8, 30, dtype=torch.float32)
    result = refine_pose(omega0, t0, X, x)
    assert result.x.dtype == torch.float32
    assert result.converged.all(), result.status_names()
    torch.testing.assert_close(result.omega, omega, atol=2e-4, rtol=0)
    torch.testing.assert_close(result.t, t, atol=2e-4, rtol=0)


def test_batch_equals_each_problem_alone():
    _, _, X, x, omega0, t0 = pose_problems(6, 25, noise=2e-3, seed=3)
    batch = refine_pose(omega0, t0, X, x)
    for k in range(6):
        alone = refine_pose(omega0[k : k + 1], t0[k : k + 1], X[k : k + 1], x[k : k + 1])
        torch.testing.assert_close(alone.x[0], batch.x[k], atol=1e-13, rtol=0)
        assert alone.iterations[0] == batch.iterations[k]
        assert alone.status[0] == batch.status[k]
        torch.testing.assert_close(alone.final_cost[0], batch.final_cost[k], atol=0, rtol=1e-12)


def test_ragged_poses_with_mask_equal_unpadded_problems():
    _, _, X, x, omega0, t0 = pose_problems(3, 30, noise=1e-3, seed=4)
    counts = [30, 12, 5]
    mask = torch.arange(30)[None] < torch.tensor(counts)[:, None]
    # Garbage in the padding, including points at depth 0 and behind the camera.
    X_padded = torch.where(mask[..., None], X, torch.nan)
    x_padded = torch.where(mask[..., None], x, 1e6)
    batch = refine_pose(omega0, t0, X_padded, x_padded, mask=mask)
    assert batch.converged.all()
    for k, n in enumerate(counts):
        alone = refine_pose(omega0[k : k + 1], t0[k : k + 1], X[k : k + 1, :n], x[k : k + 1, :n])
        torch.testing.assert_close(alone.x[0], batch.x[k], atol=1e-12, rtol=0)
        torch.testing.assert_close(alone.final_cost[0], batch.final_cost[k], atol=1e-20, rtol=1e-10)


def test_robust_pose_with_outliers():
    omega, _, X, x, omega0, t0 = pose_problems(8, 60, noise=1e-3, seed=5)
    g = torch.Generator().manual_seed(6)
    outliers = torch.rand(8, 60, generator=g) < 0.2
    x_bad = torch.where(outliers[..., None], x + 0.3 * torch.randn(x.shape, generator=g, dtype=F64), x)
    plain = refine_pose(omega0, t0, X, x_bad)
    robust = refine_pose(omega0, t0, X, x_bad, loss="cauchy", loss_scale=3e-3, max_iterations=100)
    err_plain = (plain.omega - omega).norm(dim=-1)
    err_robust = (robust.omega - omega).norm(dim=-1)
    assert (err_robust < err_plain).all()
    assert err_robust.max() < 5e-3


def test_degenerate_poses_get_their_status_and_leave_others_alone():
    _, _, X, x, omega0, t0 = pose_problems(5, 20, noise=1e-3, seed=7)
    mask = torch.ones(5, 20, dtype=torch.bool)
    mask[1, 2:] = False  # two points: too few
    X_bad = X.clone()
    X_bad[3, 0] = torch.tensor([0.0, 0.0, -100.0], dtype=F64)  # far behind every camera near the origin
    result = refine_pose(omega0, t0, X_bad, x, mask=mask)
    assert result.status[1] == Status.TOO_FEW_RESIDUALS
    assert result.status[3] == Status.POINTS_BEHIND_CAMERA
    for k in (1, 3):
        assert torch.equal(result.omega[k], omega0[k]) and torch.equal(result.t[k], t0[k])
    good = [0, 2, 4]
    assert result.converged[good].all()
    alone = refine_pose(omega0[good], t0[good], X[good], x[good])
    torch.testing.assert_close(result.x[good], alone.x, atol=1e-13, rtol=0)


def test_steps_through_the_camera_plane_are_rejected():
    """A start so far off that a full Gauss-Newton step would flip points: depths stay positive."""
    omega, t, X, x, _, _ = pose_problems(4, 20, seed=8)
    t0 = t.clone()
    t0[:, 2] -= 3.0  # camera just in front of the points
    R0 = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    assert (((R0[:, None] @ X.unsqueeze(-1)).squeeze(-1) + t0[:, None])[..., 2] > 0).all()
    result = refine_pose(omega, t0, X, x, max_iterations=100)
    R = torch_imgeom.angle_axis_to_rotation_matrix(result.omega)
    depth = ((R[:, None] @ X.unsqueeze(-1)).squeeze(-1) + result.t[:, None])[..., 2]
    assert (depth > 0).all()
    assert (result.final_cost <= result.initial_cost).all()


def test_refine_pose_rejects_bad_arguments():
    _, _, X, x, omega0, t0 = pose_problems(2, 5)
    with pytest.raises(ValueError, match=r"refine_pose: argument 'x' must have shape \(2, 5, 2\), got \(2, 4, 2\)"):
        refine_pose(omega0, t0, X, x[:, :4])
    with pytest.raises(ValueError, match=r"argument 'omega' must have shape \(B, 3\), got \(2, 4\)"):
        refine_pose(torch.zeros(2, 4, dtype=F64), t0, X, x)
    with pytest.raises(TypeError, match=r"must share one dtype"):
        refine_pose(omega0.float(), t0, X, x)
    with pytest.raises(ValueError, match=r"'mask' must have shape \(2, 5\)"):
        refine_pose(omega0, t0, X, x, mask=torch.ones(2, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"must have B = 2 rows"):
        refine_pose(omega0[:1], t0[:1], X, x)


# --- homographies ------------------------------------------------------------------------


def test_dlt_recovers_noise_free_homographies():
    H, x1, x2 = homography_problems(10, 12)
    assert same_up_to_scale(homography_dlt(x1, x2), H) < 1e-10
    mask = torch.ones(10, 12, dtype=torch.bool)
    mask[:, 8:] = False
    x2_bad = torch.where(mask[..., None], x2, 100.0)
    assert same_up_to_scale(homography_dlt(x1, x2_bad, mask=mask), H) < 1e-10


def test_noise_free_homographies_converge_to_ground_truth():
    H, x1, x2 = homography_problems(12, 15)
    g = torch.Generator().manual_seed(9)
    H0 = H + 0.02 * torch.randn(H.shape, generator=g, dtype=F64)
    result = refine_homography(H0, x1, x2, **TIGHT)
    assert result.converged.all(), result.status_names()
    assert same_up_to_scale(result.H, H) < 1e-10
    torch.testing.assert_close(torch.linalg.matrix_norm(result.H), torch.ones(12, dtype=F64))
    assert (result.final_cost < 1e-20).all()


def test_sphere_update_wraps_parameters():
    """Starting with H[0, 0] ~ 0, ||v|| ~ pi: steps cross the boundary and eq. 4 brings them back."""
    H, x1, x2 = homography_problems(6, 15, seed=10)
    H = H.clone()
    H[:, 0, 0] = 1e-3 * torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0], dtype=F64)
    x2 = torch_imgeom.apply_homography(H[:, None], torch.cat([x1, torch.ones(6, 15, 1, dtype=F64)], -1))
    g = torch.Generator().manual_seed(11)
    H0 = H + 0.01 * torch.randn(H.shape, generator=g, dtype=F64)
    seen_norms = []

    def watch(v, dv):
        out = torch_imgeom.normalize_homogeneous_parameter(v + dv)
        seen_norms.append(float((v + dv).norm(dim=-1).max()))
        return out

    result = refine_homography(H0, x1, x2, **TIGHT)
    assert (result.x.norm(dim=-1) <= math.pi + 1e-12).all()
    assert same_up_to_scale(result.H, H) < 1e-10
    # The same problem with the wrap observed: some raw step did leave the ball.
    levenberg_marquardt(
        lambda v, index: _homography_residuals(v, x1[index], x2[index]),
        torch_imgeom.parameterize_homogeneous(H0.reshape(6, 9)),
        update_fn=watch,
        indexed=True,
        residual_block_size=2,
    )
    assert max(seen_norms) > math.pi


def _homography_residuals(v, x1, x2):
    from torch_imgeom import jacobians

    h, J_h = jacobians.deparameterize_homogeneous(v)
    x1_h = torch.cat([x1, torch.ones_like(x1[..., :1])], -1)
    mapped, J_H, _ = jacobians.apply_homography(h.reshape(-1, 1, 3, 3), x1_h)
    return (mapped - x2).flatten(1), (J_H @ J_h.unsqueeze(1)).flatten(1, 2)


def test_homography_jacobian_chain_matches_autograd():
    H, x1, x2 = homography_problems(3, 6, seed=12)
    v = torch_imgeom.parameterize_homogeneous(H.reshape(3, 9))
    _, J = _homography_residuals(v, x1, x2)

    def residual(v_one, x1_one, x2_one):
        h = torch_imgeom.deparameterize_homogeneous(v_one).reshape(3, 3)
        x1_h = torch.cat([x1_one, torch.ones_like(x1_one[..., :1])], -1)
        return (torch_imgeom.apply_homography(h, x1_h) - x2_one).flatten()

    expected = torch.func.vmap(torch.func.jacrev(residual))(v, x1, x2)
    torch.testing.assert_close(J, expected, atol=1e-12, rtol=0)


def test_noisy_homographies_improve_on_dlt_and_match_alone():
    _, x1, x2 = homography_problems(5, 40, noise=1e-3, seed=13)
    H0 = homography_dlt(x1, x2)
    result = refine_homography(H0, x1, x2)
    assert result.converged.all()
    assert (result.final_cost <= result.initial_cost).all()
    for k in range(5):
        alone = refine_homography(H0[k : k + 1], x1[k : k + 1], x2[k : k + 1])
        torch.testing.assert_close(alone.x[0], result.x[k], atol=1e-13, rtol=0)


def test_refine_homography_rejects_bad_arguments():
    H, x1, x2 = homography_problems(2, 6)
    with pytest.raises(ValueError, match=r"'H' must have shape \(B, 3, 3\), got \(2, 9\)"):
        refine_homography(H.reshape(2, 9), x1, x2)
    with pytest.raises(ValueError, match=r"'x2' must have shape \(2, 6, 2\), got \(2, 6, 3\)"):
        refine_homography(H, x1, torch.zeros(2, 6, 3, dtype=F64))


def test_chunked_evaluation_gives_the_same_result():
    _, _, X, x, omega0, t0 = pose_problems(7, 20, noise=1e-3, seed=14)
    whole = refine_pose(omega0, t0, X, x, chunk_size=None)
    chunked = refine_pose(omega0, t0, X, x, chunk_size=3)
    torch.testing.assert_close(chunked.x, whole.x, atol=1e-15, rtol=0)
    assert torch.equal(chunked.iterations, whole.iterations) and torch.equal(chunked.status, whole.status)
    with pytest.raises(ValueError, match=r"'chunk_size' must be a positive int or None, got 0"):
        refine_pose(omega0, t0, X, x, chunk_size=0)


def test_underdetermined_problems_are_flagged_without_a_mask():
    H, x1, x2 = homography_problems(2, 3)  # 6 residuals for 8 parameters
    result = refine_homography(H, x1, x2)
    assert result.status_names() == ["TOO_FEW_RESIDUALS"] * 2
    torch.testing.assert_close(result.H, H / torch.linalg.matrix_norm(H, keepdim=True) * torch.sign(H[:, :1, :1]))


# --- numerical failures are never convergence ------------------------------------------------


def test_non_finite_jacobian_at_the_start_is_a_numerical_failure():
    targets = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)

    def residual_fn(x):
        J = torch.diag_embed(2.0 * x)
        J[0, 0, 1] = float("nan")  # problem 0 only
        return x * x - targets, J

    result = levenberg_marquardt(residual_fn, torch.ones(2, 2, dtype=torch.float64))
    assert result.status_names() == ["NUMERICAL_FAILURE", "GRADIENT_TOLERANCE"]
    assert torch.equal(result.x[0], torch.ones(2, dtype=torch.float64))  # left at x0


def test_non_finite_jacobian_later_rejects_the_step_and_is_never_a_convergence():
    """Past x = 1.5 the Jacobian is nan: the solver must not report converging there."""

    def residual_fn(x):
        J = torch.diag_embed(2.0 * x)
        J = torch.where((x > 1.5).unsqueeze(-1), float("nan"), J)
        return x * x - 4.0, J  # the root x = 2 lies where J is nan

    result = levenberg_marquardt(residual_fn, torch.ones(1, 1, dtype=torch.float64), max_iterations=200)
    assert result.status_names() == ["NUMERICAL_FAILURE"]
    assert float(result.x[0, 0]) <= 1.5  # never moved to a point it cannot linearize at


def test_residuals_non_finite_at_every_trial_step_are_a_numerical_failure():
    calls = {"n": 0}

    def residual_fn(x):
        calls["n"] += 1
        r = x * x - 2.0
        if calls["n"] > 1:  # every candidate: nan
            r = torch.full_like(r, float("nan"))
        return r, torch.diag_embed(2.0 * x)

    result = levenberg_marquardt(residual_fn, torch.ones(1, 1, dtype=torch.float64), max_iterations=2000)
    assert result.status_names() == ["NUMERICAL_FAILURE"]
    assert torch.equal(result.x, torch.ones(1, 1, dtype=torch.float64))
    assert float(result.final_cost[0]) == pytest.approx(0.5)


def test_refine_pose_checks_the_mask_device():
    omega, t = torch.zeros(2, 3), torch.zeros(2, 3)
    X = torch.randn(2, 5, 3) + torch.tensor([0.0, 0.0, 5.0])
    x = torch.zeros(2, 5, 2)
    with pytest.raises(ValueError, match=r"refine_pose: argument 'mask' must be on cpu like 'X', got meta"):
        refine_pose(omega, t, X, x, mask=torch.ones(2, 5, dtype=torch.bool, device="meta"))


@pytest.mark.parametrize("n", [0, 1, 3])
def test_homography_dlt_needs_four_correspondences(n):
    x1 = torch.rand(2, n, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=rf"homography_dlt: a homography needs at least 4 correspondences.*got {n}"):
        homography_dlt(x1, x1)


def test_homography_dlt_counts_the_kept_correspondences():
    x1 = torch.rand(1, 6, 2, dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False, False, False]])
    with pytest.raises(ValueError, match=r"at least 4 correspondences per problem, got 3"):
        homography_dlt(x1, x1, mask=mask)


# --- refine_pose's C++ solve takes the batched minimizer's steps ----------------------------


def _pose_scenario(name, dtype=F64):
    """(args, kwargs) of refine_pose for one scenario of the parity test."""
    if name == "noise-free":
        _, _, X, x, omega0, t0 = pose_problems(12, 30, dtype=dtype)
        return (omega0, t0, X, x), dict(TIGHT)
    if name == "noisy":
        _, _, X, x, omega0, t0 = pose_problems(40, 50, noise=2e-3, seed=11, dtype=dtype)
        return (omega0, t0, X, x), {}
    if name in ("huber", "cauchy"):
        _, _, X, x, omega0, t0 = pose_problems(20, 60, noise=1e-3, seed=5, dtype=dtype)
        g = torch.Generator().manual_seed(6)
        outliers = torch.rand(20, 60, generator=g) < 0.2
        x = torch.where(outliers[..., None], x + 0.3 * torch.randn(x.shape, generator=g, dtype=dtype), x)
        return (omega0, t0, X, x), {"loss": name, "loss_scale": 3e-3, "max_iterations": 100}
    if name == "ragged-weighted":
        _, _, X, x, omega0, t0 = pose_problems(6, 30, noise=1e-3, seed=4, dtype=dtype)
        mask = torch.arange(30)[None] < torch.tensor([30, 12, 5, 3, 2, 30])[:, None]
        weights = 0.5 + torch.rand(6, 30, generator=torch.Generator().manual_seed(1), dtype=dtype)
        weights[5, ::3] = 0.0
        X = torch.where(mask[..., None], X, torch.nan)
        return (omega0, t0, X, x), {"mask": mask, "weights": weights}
    if name == "degenerate":
        _, _, X, x, omega0, t0 = pose_problems(5, 20, noise=1e-3, seed=7, dtype=dtype)
        X = X.clone()
        X[3, 0] = torch.tensor([0.0, 0.0, -100.0], dtype=dtype)  # behind at the start
        t0 = t0.clone()
        t0[4, 2] -= 3.0  # steps that would cross the camera plane
        return (omega0, t0, X, x), {"max_iterations": 100}
    if name == "few-iterations":
        _, _, X, x, omega0, t0 = pose_problems(10, 20, noise=1e-3, seed=9, dtype=dtype)
        return (omega0, t0, X, x), {"max_iterations": 2, "initial_trust_region_radius": 1e-3}
    raise AssertionError(name)


POSE_SCENARIOS = ["noise-free", "noisy", "huber", "cauchy", "ragged-weighted", "degenerate", "few-iterations"]


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
@pytest.mark.parametrize("scenario", POSE_SCENARIOS)
def test_cpp_pose_solve_takes_the_batched_minimizer_s_steps(scenario):
    args, kwargs = _pose_scenario(scenario)
    with torch_imgeom.use_backend("torch"):
        ref = refine_pose(*args, **kwargs)
    with torch_imgeom.use_backend("cpp"):
        out = refine_pose(*args, **kwargs)
    assert out.status_names() == ref.status_names()
    assert torch.equal(out.iterations, ref.iterations)
    torch.testing.assert_close(out.x, ref.x, atol=1e-9, rtol=0)
    torch.testing.assert_close(out.initial_cost, ref.initial_cost, atol=1e-24, rtol=1e-11, equal_nan=True)
    torch.testing.assert_close(out.final_cost, ref.final_cost, atol=1e-24, rtol=1e-8, equal_nan=True)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
@pytest.mark.parametrize("scenario", ["noisy", "huber", "ragged-weighted"])
def test_cpp_pose_solve_in_float32_matches_float64(scenario):
    # float32 accumulates J^T J in double on the C++ path: it converges where float64 does,
    # to float32's precision (measured, not assumed: the bounds below hold with margin).
    args64, kwargs64 = _pose_scenario(scenario)
    args32 = tuple(a.float() for a in args64)  # the same problem, rounded to float32
    kwargs32 = {
        k: v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in kwargs64.items()
    }
    with torch_imgeom.use_backend("cpp"):
        ref, out = refine_pose(*args64, **kwargs64), refine_pose(*args32, **kwargs32)
    assert out.x.dtype == torch.float32
    both = ref.converged & out.converged
    assert both.sum() >= ref.converged.sum() - 1
    assert float((out.x.double() - ref.x)[both].abs().max()) < 2e-4


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
def test_cpp_pose_solve_is_the_same_on_any_thread_count():
    args, kwargs = _pose_scenario("noisy")
    before = torch.get_num_threads()
    try:
        runs = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            runs.append(refine_pose(*args, **kwargs))
    finally:
        torch.set_num_threads(before)
    assert torch.equal(runs[0].x, runs[1].x) and torch.equal(runs[0].iterations, runs[1].iterations)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
def test_the_raw_pose_solver_op_checks_its_arguments():
    op = torch.ops.torch_imgeom.refine_pose_lm
    x0, X, x = torch.zeros(2, 6, dtype=F64), torch.zeros(2, 5, 3, dtype=F64), torch.zeros(2, 5, 2, dtype=F64)
    keep, none = torch.ones(2, 5, dtype=F64), torch.empty(0, dtype=torch.bool)
    options = [50.0, 1e-6, 1e-10, 1e-8, 1e4, 1e16, 1e-32, 1e-3, 1e-6, 1e32]
    with pytest.raises(ValueError, match=r"argument 'x' must have shape \(2, 5, 2\), got \(2, 4, 2\)"):
        op(x0, X, x[:, :4], keep, none, 0, 1.0, options)
    with pytest.raises(ValueError, match=r"'options' must have 10 entries"):
        op(x0, X, x, keep, none, 0, 1.0, options[:3])
    with pytest.raises(ValueError, match=r"'loss' must be 0"):
        op(x0, X, x, keep, none, 7, 1.0, options)
    with pytest.raises(TypeError, match=r"share one dtype"):
        op(x0, X.float(), x, keep, none, 0, 1.0, options)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="C++ extension not built")
def test_the_cpp_cauchy_cost_is_torch_s_log1p_over_every_scale():
    """The C++ solve's Cauchy cost has its own log1p on lanes (refine_loops.h); its initial cost,
    camera by camera with one point each, against 0.5 a^2 torch.log1p(s / a^2): s / a^2 from 0
    and subnormals through the sqrt(2) - 1 switch and powers of two to 1e300, then inf and nan.
    Both log1p are within an ulp of the truth, and the C++ path's s / a^2 is s times 1 / a^2 (half
    an ulp more): 2.5 ulp apart at most (1.93 measured on 2e5 points)."""
    a = 1e-2
    ratio = torch.cat(
        [
            10 ** torch.linspace(-40, 300, 20001, dtype=F64),
            torch.tensor([0.0, 5e-324, 1e-310, 2.0**-53, 2.0**-52, 1.0, 2.0, 3.0, 2.0**52, 2.0**53], dtype=F64),
            math.sqrt(2) - 1 + torch.linspace(-1e-15, 1e-15, 11, dtype=F64),
            2.0 ** torch.arange(-60.0, 60.0, dtype=F64) - 1,
        ]
    ).clamp_min(0.0)
    residual = torch.cat([(ratio * a * a).sqrt(), torch.tensor([math.inf, math.nan], dtype=F64)])
    B = residual.numel()
    X = torch.zeros(B, 1, 3, dtype=F64)
    X[..., 2] = 1.0
    x = torch.zeros(B, 1, 2, dtype=F64)
    x[:, 0, 0] = residual  # the camera at the origin projects X to (0, 0): r = (-residual, 0)
    options = [0.0, 1e-6, 1e-10, 1e-8, 1e4, 1e16, 1e-32, 1e-3, 1e-6, 1e32]
    _, cost, *_ = torch.ops.torch_imgeom.refine_pose_lm(
        torch.zeros(B, 6, dtype=F64), X, x, torch.ones(B, 1, dtype=F64), torch.empty(0, dtype=torch.bool), 2, a, options
    )
    expected = 0.5 * (a * a * torch.log1p(residual * residual / (a * a)))
    assert torch.equal(cost[-2:].isinf(), torch.tensor([True, False])) and cost[-1].isnan()
    finite = expected.isfinite()
    assert bool(finite[:-2].all())
    ulps = (cost - expected).abs()[finite] / (expected.abs()[finite] * 2.0**-52).clamp_min(2.0**-1074)
    assert float(ulps.max()) <= 2.5, float(ulps.max())
    assert bool((cost[finite][expected[finite] == 0] == 0).all())


def test_refine_pose_rejects_unknown_options_on_both_paths():
    args, _ = _pose_scenario("noisy")
    for backend in ["torch", *(["cpp"] if torch_imgeom.has_cpp_extension() else [])]:
        with torch_imgeom.use_backend(backend), pytest.raises(TypeError, match="unexpected keyword"):
            refine_pose(*args, no_such_option=1)
        with torch_imgeom.use_backend(backend), pytest.raises(ValueError, match="max_iterations"):
            refine_pose(*args, max_iterations=-1)
