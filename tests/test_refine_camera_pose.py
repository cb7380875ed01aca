"""refine_pose with a COLMAP camera model (pixels, optionally the intrinsics): against pycolmap
4.2.1's refine_absolute_pose (COLMAP's RefineAbsolutePose: Cauchy loss of scale 1), a stationary
point at the end, ragged masks, behind-camera starts and bad arguments. Gradients through it are
checked with the other solvers' (tests/test_differentiable_solvers.py, refine_pose_camera_model)."""

import math

import numpy as np
import pycolmap
import pytest
import torch

from torch_imgeom import cameras, rotate_angle_axis
from torch_imgeom.colmap import _quaternion_to_angle_axis, _rotation, rotation_matrix_to_quaternion
from torch_imgeom.lm import Loss, Status
from torch_imgeom.refine import refine_pose

F64 = torch.float64
TIGHT = {"gradient_tolerance": 1e-12, "function_tolerance": 1e-15, "parameter_tolerance": 1e-15, "max_iterations": 200}


def problems(name, B=3, N=40, noise=0.5, seed=0):
    g = torch.Generator().manual_seed(seed)
    spec = cameras.model(name)
    params = cameras._sample_params(spec, torch.Generator().manual_seed(seed + 1), ())
    omega = 0.2 * torch.randn(B, 3, generator=g, dtype=F64)
    t = 0.3 * torch.randn(B, 3, generator=g, dtype=F64)
    camera_point = torch.randn(B, N, 3, generator=g, dtype=F64) * torch.tensor([0.8, 0.6, 0.5], dtype=F64)
    camera_point[..., 2] += 4.0
    X = _rotation(-omega)[:, None].matmul((camera_point - t[:, None]).unsqueeze(-1)).squeeze(-1)
    x = spec.project(params, camera_point) + noise * torch.randn(B, N, 2, generator=g, dtype=F64)
    return spec, params, omega, t, X, x


def cost(spec, params, omega, t, X, x):
    r = spec.project(params, rotate_angle_axis(omega[:, None], X) + t[:, None]) - x
    return 0.5 * Loss("cauchy", 1.0).rho((r * r).sum(-1))[0].sum(-1)


@pytest.mark.parametrize("name", ["SIMPLE_RADIAL", "OPENCV", "OPENCV_FISHEYE"])
@pytest.mark.parametrize("intrinsics", [False, True], ids=["pose", "pose-and-intrinsics"])
def test_reaches_pycolmap_s_refine_absolute_pose(name, intrinsics):
    spec, params, omega, t, X, x = problems(name)
    start_w, start_t = omega + 0.02, t + 0.05
    ours = refine_pose(
        start_w, start_t, X, x, camera_model=name, camera_params=params, loss="cauchy",
        refine_focal_length=intrinsics, refine_extra_params=intrinsics, **TIGHT,
    )  # fmt: skip
    assert bool((ours.status != Status.MAX_ITERATIONS).all()), ours.status_names()
    options = pycolmap.AbsolutePoseRefinementOptions()
    options.gradient_tolerance = 1e-12
    options.refine_focal_length = options.refine_extra_params = intrinsics
    for b in range(X.shape[0]):
        q = rotation_matrix_to_quaternion(_rotation(start_w[b])).numpy()
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), start_t[b].numpy())
        camera = pycolmap.Camera(model=name, width=640, height=480, params=params.numpy())
        out = pycolmap.refine_absolute_pose(
            pose, x[b].numpy(), X[b].numpy(), np.ones(X.shape[1], bool), camera, options
        )
        quat = out["cam_from_world"].rotation.quat  # (x, y, z, w)
        w = _quaternion_to_angle_axis(torch.tensor([quat[3], quat[0], quat[1], quat[2]], dtype=F64))
        tt = torch.tensor(out["cam_from_world"].translation, dtype=F64)
        theirs_params = torch.tensor(camera.params, dtype=F64)
        theirs = float(cost(spec, theirs_params[None], w[None], tt[None], X[b : b + 1], x[b : b + 1]))
        mine = float(
            cost(
                spec,
                ours.camera_params[b : b + 1],
                ours.omega[b : b + 1],
                ours.t[b : b + 1],
                X[b : b + 1],
                x[b : b + 1],
            )
        )
        assert math.isclose(mine, float(ours.final_cost[b]), rel_tol=1e-12)
        # pycolmap stops at Ceres's function tolerance (1e-6): ours is the tighter minimum, at most equal
        assert mine <= theirs * (1 + 1e-12)
        assert mine >= theirs * (1 - 1e-5)
        assert float((w - ours.omega[b]).abs().max()) < 1e-4
        assert float((tt - ours.t[b]).abs().max()) < 1e-3
        # the focal lengths are well determined; high-order distortion terms (fisheye k3, k4) are not,
        # and pycolmap's early stop leaves them percents away: the costs above are the comparison
        focal = slice(0, spec.focal)
        assert float(((theirs_params - ours.camera_params[b])[focal] / theirs_params[focal]).abs().max()) < 1e-3
        if not intrinsics:
            assert torch.equal(ours.camera_params[b], params)


def test_the_solution_is_a_stationary_point():
    spec, params, omega, t, X, x = problems("OPENCV", seed=4)
    result = refine_pose(
        omega + 0.02, t + 0.05, X, x, camera_model=spec, camera_params=params,
        refine_focal_length=True, refine_principal_point=True, refine_extra_params=True, **TIGHT,
    )  # fmt: skip
    assert result.x.shape == (3, 14) and bool(result.converged.all())
    w = result.omega.clone().requires_grad_()
    tt = result.t.clone().requires_grad_()
    p = result.camera_params.clone().requires_grad_()
    r = spec.project(p[:, None], rotate_angle_axis(w[:, None], X) + tt[:, None]) - x
    (0.5 * (r * r).sum()).backward()
    # cost ~20 px^2, Jacobians ~500 px per radian: |g| <= 1e-5 is 1e-9 of the terms it sums
    assert float(w.grad.abs().max()) < 1e-5 and float(tt.grad.abs().max()) < 1e-5
    assert float(p.grad.abs().max()) < 1e-5


def test_masks_drop_points_and_behind_camera_starts_are_reported():
    spec, params, omega, t, X, x = problems("SIMPLE_RADIAL", N=30, seed=2)
    full = refine_pose(omega, t, X[:, :20], x[:, :20], camera_model=spec, camera_params=params, **TIGHT)
    padded_x = x.clone()
    padded_x[:, 20:] = float("nan")  # padding: anything, nan included
    mask = torch.zeros(3, 30, dtype=torch.bool)
    mask[:, :20] = True
    masked = refine_pose(omega, t, X, padded_x, mask=mask, camera_model=spec, camera_params=params, **TIGHT)
    assert torch.allclose(masked.x, full.x, atol=1e-10, rtol=0)
    behind = X.clone()
    behind[1, 0] = 2 * (_rotation(-omega[1]) @ (-t[1])) - behind[1, 0]  # mirrored through the camera center
    result = refine_pose(omega, t, behind, x, camera_model=spec, camera_params=params)
    assert result.status[1] == Status.POINTS_BEHIND_CAMERA and result.status[0] != Status.POINTS_BEHIND_CAMERA
    assert torch.equal(result.x[1], torch.cat([omega[1], t[1]]))
    free = {"camera_model": spec, "camera_params": params, "refine_focal_length": True, "refine_extra_params": True}
    few = refine_pose(omega, t, X[:, :3], x[:, :3], **free)
    assert bool((few.status == Status.TOO_FEW_RESIDUALS).all())  # 6 residuals, 8 unknowns (f, k free)
    assert not bool((refine_pose(omega, t, X[:, :4], x[:, :4], **free).status == Status.TOO_FEW_RESIDUALS).any())


def test_bad_camera_arguments():
    _, params, omega, t, X, x = problems("OPENCV", B=2, N=6)
    with pytest.raises(ValueError, match=r"'camera_params' must have shape \(8,\) or \(2, 8\) for OPENCV"):
        refine_pose(omega, t, X, x, camera_model="OPENCV", camera_params=params[:4])
    with pytest.raises(TypeError, match="must share one dtype"):
        refine_pose(omega, t, X, x, camera_model="OPENCV", camera_params=params.float())
    with pytest.raises(ValueError, match="unknown camera model"):
        refine_pose(omega, t, X, x, camera_model="KANNALA", camera_params=params)
    with pytest.raises(TypeError, match="'camera_model' must be a model name"):
        refine_pose(omega, t, X, x, camera_model=3, camera_params=params)
    with pytest.raises(NotImplementedError, match="unroll"):
        refine_pose(
            omega, t, X, x.clone().requires_grad_(), camera_model="OPENCV", camera_params=params, backward="unroll"
        )


def test_float32_runs_and_lands_near_float64():
    spec, params, omega, t, X, x = problems("OPENCV_FISHEYE", seed=5)
    double = refine_pose(omega + 0.02, t + 0.05, X, x, camera_model=spec, camera_params=params)
    single = refine_pose(
        (omega + 0.02).float(),
        (t + 0.05).float(),
        X.float(),
        x.float(),
        camera_model=spec,
        camera_params=params.float(),
    )
    assert single.x.dtype == torch.float32 and bool(single.converged.all())
    assert float((single.x.double() - double.x).abs().max()) < 1e-3
