"""COLMAP's 18 camera models (torch_imgeom/cameras.py) against pycolmap 4.2.1 (a test extra), over
the whole image: projection, unprojection, rays, failures; Jacobians against central differences;
edge branches; bad input. The registry tests (test_ops_*, test_transforms.py) cover each model's
two ops like every other op."""

import math

import numpy as np
import pycolmap
import pytest
import torch

from torch_imgeom import cameras, jacobians, use_backend

F64 = torch.float64
MODELS = list(cameras.MODELS.values())
BACKENDS = ["cpp", "torch"]  # both run Newton (csrc/imgeom_unprojections.h, cameras.py's _undistort)
W, H = 640, 480


def draw_params(model, seed):
    return cameras._sample_params(model, torch.Generator().manual_seed(seed), ())


def colmap_camera(model, params):
    camera = pycolmap.Camera(model=model.name, width=W, height=H, params=params.numpy())
    assert camera.verify_params()
    return camera


def grid():
    """Pixels over the whole image, corners included."""
    u, v = np.meshgrid(np.linspace(0, W, 33), np.linspace(0, H, 25))
    return np.stack([u, v], -1).reshape(-1, 2)


@pytest.fixture(scope="module")
def scenes():
    """Per model, three parameter draws with pycolmap's camera, the image grid and camera points
    of those pixels at depths 0.5 to 10 (unprojected by pycolmap), plus points behind the camera."""
    rng = np.random.default_rng(0)
    out = {}
    for model in MODELS:
        draws = []
        for seed in range(3):
            params = draw_params(model, seed)
            camera = colmap_camera(model, params)
            pixels = grid()
            rays = camera.cam_ray_from_img(pixels)
            points = rays * rng.uniform(0.5, 10.0, (len(pixels), 1))
            special = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, -1.0], [0.0, 0.0, 1.0], [1e-12, -1e-12, 1.0]])
            draws.append((params, camera, pixels, np.concatenate([points, special])))
        out[model.name] = draws
    return out


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_projection_is_colmap_s_to_a_picopixel_with_its_failures(model, scenes):
    for params, camera, _, points in scenes[model.name]:
        ours = model.project(params, torch.from_numpy(points)).numpy()
        theirs = camera.img_from_cam(points)
        assert np.array_equal(np.isnan(ours), np.isnan(theirs)), model.name
        assert np.nanmax(np.abs(ours - theirs)) <= 1e-9, np.nanmax(np.abs(ours - theirs))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_unprojection_inverts_the_projection_and_is_colmap_s(model, backend, scenes):
    """Ours solves to machine precision: its round trip is 1e-9 px or better; COLMAP's Newton stops
    at a step of 1e-5 (normalized), so the two agree to COLMAP's own error (measured 1.5e-11)."""
    with use_backend(backend):
        _check_unprojection(model, scenes)


def _check_unprojection(model, scenes):
    for params, camera, pixels, _ in scenes[model.name]:
        x = torch.from_numpy(pixels)
        U = model.unproject(params, x)
        theirs = camera.cam_from_img(pixels)
        if model.name == "EQUIRECTANGULAR":  # z = 1 points exist for the front half only
            front = ~np.isnan(theirs[:, 0])
            assert 0 < front.sum() < len(pixels)
            assert np.array_equal(np.isnan(U.numpy()[:, 0]), ~front)
        else:
            assert not torch.isnan(U).any()
        ok = ~torch.isnan(U[:, 0])
        assert torch.equal(U[ok, 2], torch.ones_like(U[ok, 2]))
        assert np.nanmax(np.abs(U.numpy()[:, :2] - theirs)) <= 1e-9
        back = model.project(params, U[ok])
        assert float((back - x[ok]).abs().max()) <= 1e-9
        rays = model.unproject_ray(params, x)
        assert np.abs(rays.numpy() - camera.cam_ray_from_img(pixels)).max() <= 1e-9


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_jacobians_equal_central_differences(model):
    """Both ops' analytic (project) and implicit (unproject) Jacobians against central differences
    of the values, at random parameters and points (the registry tests compare them with autograd)."""
    gen = torch.Generator().manual_seed(5)
    for op in (model.project_op, model.unproject_op):
        inputs = op.sample(gen, [(6,), (6,)])
        _, *jacs = op.explicit_jacobians(*inputs)
        for i, J in enumerate(jacs):
            h = 1e-6 * (1 + inputs[i].abs())
            for j in range(inputs[i].shape[-1]):
                plus, minus = [x.clone() for x in inputs], [x.clone() for x in inputs]
                plus[i][..., j] += h[..., j]
                minus[i][..., j] -= h[..., j]
                fd = (op.value(*plus) - op.value(*minus)) / (2 * h[..., j : j + 1])
                scale = 1 + J.abs().amax()
                assert float((J[..., j] - fd).abs().max() / scale) <= 1e-6, (op.name, i, j)


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.name)
def test_gradcheck_through_project_and_unproject(model):
    gen = torch.Generator().manual_seed(6)
    for op in (model.project_op, model.unproject_op):
        inputs = [x.requires_grad_(True) for x in op.sample(gen, [(3,), (3,)])]
        assert torch.autograd.gradcheck(op, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_the_branches_near_the_axis_and_fov_s_small_angle_are_differentiable():
    """Fisheye planes at r = 0 (COLMAP's r <= eps branch) and 1e-9; FOV at omega^2 < 1e-4 and at
    r^2 < 1e-4 (its two series): Jacobians against central differences."""
    cases = [
        (cameras.OPENCV_FISHEYE, [[0.0, 0.0, 2.0], [1e-9, 2e-9, 1.0], [0.3, -0.2, 1.0]]),
        (cameras.FOV, [[0.0, 0.0, 2.0], [0.004, 0.003, 1.0], [0.3, 0.2, 1.0]]),
    ]
    for model, points in cases:
        X = torch.tensor(points, dtype=F64)
        for omega in [0.005, 0.5] if model is cameras.FOV else [None]:
            params = draw_params(model, 1).expand(len(points), -1).clone()
            if omega is not None:
                params[:, -1] = omega
            _, J_params, J_X = model.project_jacobians(params, X)
            for J, arg in ((J_params, 0), (J_X, 1)):
                inputs = [params, X]
                for j in range(inputs[arg].shape[-1]):
                    h = 1e-7
                    plus, minus = [t.clone() for t in inputs], [t.clone() for t in inputs]
                    plus[arg][:, j] += h
                    minus[arg][:, j] -= h
                    fd = (model.project_value(*plus) - model.project_value(*minus)) / (2 * h)
                    assert torch.allclose(J[..., j], fd, rtol=1e-5, atol=1e-5), (model.name, omega, arg, j)
    # the branch r = 0 is exact: the fisheye plane's Jacobian there is the identity's
    _, _, J_X = cameras.SIMPLE_FISHEYE.project_jacobians(
        draw_params(cameras.SIMPLE_FISHEYE, 0), X[:1] * 0 + torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    )
    f = float(draw_params(cameras.SIMPLE_FISHEYE, 0)[0])
    assert torch.allclose(J_X[0, :, :2], f * torch.eye(2, dtype=F64), rtol=1e-15, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_failures_are_nan_with_nan_derivatives_never_zeros(backend):
    """A point behind the camera (COLMAP's cheirality test), an equirectangular pixel of the back
    half (no z = 1 point), a pixel past a distortion's range (Newton does not converge)."""
    with use_backend(backend):
        _check_failures()


def _check_failures():
    X = torch.tensor([[0.1, 0.2, -1.0]], dtype=F64, requires_grad=True)
    params = draw_params(cameras.OPENCV, 0).requires_grad_(True)
    x = cameras.OPENCV.project(params, X)
    assert torch.isnan(x).all()
    x.sum().backward()
    assert torch.isnan(X.grad).all() and torch.isnan(params.grad).all()
    back = torch.tensor([[10.0, 240.0]], dtype=F64, requires_grad=True)  # behind: x < W / 4
    U = cameras.EQUIRECTANGULAR.unproject(torch.tensor([640.0, 480.0], dtype=F64), back)
    assert torch.isnan(U).all()
    U.sum().backward()
    assert torch.isnan(back.grad).all()
    # k = -0.5: r (1 + k r^2) peaks at r = 0.816 (0.544 normalized): a pixel beyond has no preimage
    params = torch.tensor([500.0, 320.0, 240.0, -0.5], dtype=F64)
    far = torch.tensor([[320.0 + 500 * 0.6, 240.0]], dtype=F64, requires_grad=True)
    U = cameras.SIMPLE_RADIAL.unproject(params, far)
    assert torch.isnan(U).all()
    U.sum().backward()
    assert torch.isnan(far.grad).all()
    far = far.detach()
    # every model: pixels far outside the image (some have preimages, some not), nan where
    # Newton fails, on both backends alike (a separate call per backend, in float32 too)
    for model in MODELS:
        for dtype in (torch.float32, F64):
            p = draw_params(model, 1).to(dtype)
            wild = torch.tensor([[-5000.0, 240.0], [320.0, 9000.0], [3e4, -3e4], [1e30, 0.0]], dtype=dtype)
            with use_backend("torch"):
                reference = model.unproject(p, wild)
            got = model.unproject(p, wild)
            assert torch.equal(got.isnan(), reference.isnan()), (model.name, dtype, got, reference)
            torch.testing.assert_close(
                got, reference, equal_nan=True, rtol=1e-4 if dtype == torch.float32 else 1e-12, atol=0
            )
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=params.numpy())
    assert np.isnan(camera.cam_from_img(far.numpy())).all()


def test_default_params_are_colmap_s():
    for model in MODELS:
        ours = model.default_params(500.0, W, H).numpy()
        theirs = pycolmap.Camera.create_from_model_name(1, model.name, 500.0, W, H).params
        assert np.array_equal(ours, theirs), model.name
        assert list(model.params) == [
            p.strip()
            for p in pycolmap.Camera(model=model.name, width=W, height=H, params=theirs).params_info.split(",")
        ]
        assert model.model_id == pycolmap.CameraModelId.__members__[model.name].value


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match=r"project_opencv: argument 'params' must have shape \(\*, 8\), got \(7,\)"):
        cameras.OPENCV.project(torch.zeros(7), torch.zeros(3))
    with pytest.raises(ValueError, match=r"unproject_fov: argument 'x' must have shape \(\*, 2\), got \(3,\)"):
        cameras.FOV.unproject(torch.zeros(5), torch.zeros(3))
    with pytest.raises(TypeError, match=r"'params'.*torch.int64"):
        cameras.PINHOLE.project(torch.zeros(4, dtype=torch.int64), torch.zeros(3))
    with pytest.raises(ValueError, match=r"unknown camera model 'OPENCV5'; COLMAP's models are SIMPLE_PINHOLE, "):
        cameras.model("OPENCV5")
    assert cameras.model("EUCM") is cameras.EUCM


def test_the_jacobian_functions_exist_for_every_model():
    for model in MODELS:
        lower = model.name.lower()
        params = draw_params(model, 2)
        x, J_params, J_X = getattr(jacobians, f"project_{lower}")(params, torch.tensor([0.1, -0.2, 2.0], dtype=F64))
        assert J_params.shape == (2, model.num_params) and J_X.shape == (2, 3)
        U, J_params, J_x = getattr(jacobians, f"unproject_{lower}")(params, x)
        assert torch.allclose(U, torch.tensor([0.05, -0.1, 1.0], dtype=F64), atol=1e-12)
        assert J_params.shape == (3, model.num_params) and J_x.shape == (3, 2)
        assert not J_x[2].any() and not J_params[2].any()
        assert math.isfinite(float(J_x.abs().sum()))
