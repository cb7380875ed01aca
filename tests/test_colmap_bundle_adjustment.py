"""colmap.bundle_adjust against pycolmap 4.2.1's bundle adjuster on pycolmap's synthetic datasets
(several camera models, noisy poses, points and keypoints, two cameras sharing intrinsics among
their images), and the shared unknowns of torch_imgeom.ba (shared_intrinsics, fixed_parameters)
it runs on: the same steps as the block layout, a zero gradient at the solution, clear errors."""

import math

import pycolmap
import pytest
import torch

import torch_imgeom
from torch_imgeom import cameras, colmap, project_points_bal
from torch_imgeom.ba import bundle_adjust, synthetic_problem
from torch_imgeom.ba.cameras import ColmapCamera

#: Every model COLMAP refines. On these datasets FULL_OPENCV (8 distortion terms) and FOV stop in
#: different local minima or stages than pycolmap (ILL_POSED: ours reached a lower cost, checked as
#: such); EUCM runs out of iterations in both, on the same path.
ILL_POSED = ("FULL_OPENCV", "FOV")
MODELS = tuple(name for name in cameras.MODELS if name not in ("EQUIRECTANGULAR", *ILL_POSED))


def _params(name: str) -> list[float]:
    """1024 x 768 camera, f = 1280, principal point near the center, half a random draw of the extras."""
    spec = cameras.model(name)
    params = spec.default_params(1280.0, 1024, 768)
    params[spec.focal : spec.focal + 2] += torch.tensor([3.0, -2.0])
    if spec.num_params > spec.focal + 2:
        drawn = cameras._sample_params(spec, torch.Generator().manual_seed(7), ())
        params[spec.focal + 2 :] = drawn[spec.focal + 2 :] * (0.2 if spec.name != "EUCM" else 1.0)
    return params.tolist()


def _dataset(name: str, tmp_path, cameras_per_rig: int = 1, seed: int = 0) -> tuple[pycolmap.Reconstruction, str]:
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 2  # two cameras, each shared by the images of its rig
    options.num_cameras_per_rig = cameras_per_rig
    options.num_frames_per_rig = 4
    options.num_points3D = 80
    options.camera_model_id = getattr(pycolmap.CameraModelId, name)
    options.camera_params = _params(name)
    reconstruction = pycolmap.synthesize_dataset(options)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.7
    noise.point3D_stddev = 0.02
    noise.rig_from_world_rotation_stddev = 0.2
    noise.rig_from_world_translation_stddev = 0.02
    pycolmap.synthesize_noise(noise, reconstruction)
    path = tmp_path / f"{name}-{cameras_per_rig}"
    path.mkdir()
    reconstruction.write_binary(str(path))
    return reconstruction, str(path)


def _pycolmap_adjust(reconstruction: pycolmap.Reconstruction, **settings) -> object:
    """pycolmap's bundle adjuster as its ``bundle_adjustment`` sets it up (TWO_CAMS_FROM_WORLD)."""
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    loss = settings.pop("loss", None)
    if loss is not None:
        options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss[0].upper())
        options.ceres.loss_function_scale = loss[1]
    for key, value in settings.items():
        setattr(options, key, value)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in sorted(reconstruction.reg_image_ids()):
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    return pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve().ceres_summary


@pytest.mark.parametrize("name", MODELS)
def test_reaches_pycolmap_s_final_cost(name, tmp_path):
    reference, path = _dataset(name, tmp_path)
    rec = colmap.read_model(path)
    assert len(rec.cameras) == 2 and rec.image_ids.numel() == 8
    summary = _pycolmap_adjust(reference)
    result = colmap.bundle_adjust(rec)
    if str(summary.termination_type).endswith("NO_CONVERGENCE"):
        assert result.status_name == "MAX_ITERATIONS" and name == "EUCM"
    else:
        assert result.converged, result.message
    assert result.num_parameters == summary.num_effective_parameters_reduced
    assert result.num_residuals == summary.num_residuals_reduced
    assert math.isclose(result.initial_cost, summary.initial_cost, rel_tol=1e-9)
    assert result.final_cost < 0.9 * result.initial_cost
    assert abs(result.final_cost - summary.final_cost) <= 1e-6 * summary.final_cost
    # the adjusted model's reprojection error is what its cost says, in pycolmap too
    out = tmp_path / "out"
    out.mkdir()
    colmap.write_model(result.reconstruction, out)
    again = pycolmap.Reconstruction(str(out))
    residuals = result.reconstruction.reprojection_residuals()
    assert math.isclose(0.5 * float((residuals**2).sum()), result.final_cost, rel_tol=1e-9)
    # pycolmap's mean error is the mean of the stored point errors, which bundle_adjust updates
    assert math.isclose(
        again.compute_mean_reprojection_error(), float(result.reconstruction.errors.mean()), rel_tol=1e-12
    )
    again.update_point_3d_errors()
    assert math.isclose(
        again.compute_mean_reprojection_error(), float(result.reconstruction.errors.mean()), rel_tol=1e-9
    )
    reference.update_point_3d_errors()
    assert math.isclose(
        again.compute_mean_reprojection_error(), reference.compute_mean_reprojection_error(), rel_tol=1e-5
    )


@pytest.mark.parametrize("name", ILL_POSED)
def test_ill_posed_models_end_no_higher_than_pycolmap(name, tmp_path):
    reference, path = _dataset(name, tmp_path)
    summary = _pycolmap_adjust(reference)
    result = colmap.bundle_adjust(colmap.read_model(path))
    assert result.final_cost <= summary.final_cost * (1 + 1e-9)
    assert result.final_cost < 0.9 * result.initial_cost


@pytest.mark.parametrize(
    "ours, theirs",
    [
        ({"refine_principal_point": True}, {"refine_principal_point": True}),
        (
            {"refine_extra_params": False, "refine_focal_length": False},
            {"refine_extra_params": False, "refine_focal_length": False},
        ),
        ({"refine_rig_from_world": False}, {"refine_rig_from_world": False}),
        ({"loss": "huber", "loss_scale": 1.0}, {"loss": ("huber", 1.0)}),
        ({"loss": "cauchy", "loss_scale": 2.0}, {"loss": ("cauchy", 2.0)}),
        ({"solver": "iterative_schur"}, {}),
    ],
    ids=["principal-point", "poses-and-points-only", "intrinsics-and-points-only", "huber", "cauchy", "iterative"],
)
def test_options_are_pycolmap_s(ours, theirs, tmp_path):
    reference, path = _dataset("SIMPLE_RADIAL", tmp_path, seed=3)
    summary = _pycolmap_adjust(reference, **theirs)
    result = colmap.bundle_adjust(colmap.read_model(path), **ours)
    assert result.converged, result.message
    assert result.num_parameters == summary.num_effective_parameters_reduced
    assert abs(result.final_cost - summary.final_cost) <= 1e-6 * summary.final_cost


def test_constant_images_and_points_stay_put(tmp_path):
    _, path = _dataset("SIMPLE_RADIAL", tmp_path, seed=4)
    rec = colmap.read_model(path)
    ids = rec.image_ids.tolist()
    point_ids = rec.point3D_ids[:5].tolist()
    result = colmap.bundle_adjust(rec, constant_image_ids=ids[2:4], constant_point3D_ids=point_ids)
    assert result.converged
    out = result.reconstruction
    assert torch.equal(out.quaternions[2:4], rec.quaternions[2:4])
    assert torch.equal(out.translations[2:4], rec.translations[2:4])
    assert torch.equal(out.points3D[:5], rec.points3D[:5])
    assert not torch.equal(out.points3D[5:], rec.points3D[5:])
    # two constant images fix the gauge: COLMAP fixes nothing more (the first image moves)
    assert not torch.equal(out.translations[0], rec.translations[0])
    # the input is unchanged, the camera of each image carries the refined intrinsics
    assert torch.equal(rec.points3D, colmap.read_model(path).points3D)
    assert all(not torch.equal(out.cameras[c].params, rec.cameras[c].params) for c in rec.cameras)


def test_the_gauge_is_colmap_s(tmp_path):
    _, path = _dataset("PINHOLE", tmp_path, seed=5)
    rec = colmap.read_model(path)
    result = colmap.bundle_adjust(rec)
    first = int(torch.argmin(rec.image_ids))
    assert torch.equal(result.reconstruction.quaternions[first], rec.quaternions[first])
    assert torch.equal(result.reconstruction.translations[first], rec.translations[first])
    free = colmap.bundle_adjust(rec, gauge=None)  # the damping holds the 7 gauge directions
    assert free.converged
    assert free.final_cost <= result.final_cost * (1 + 1e-6)


def test_bad_arguments_are_clear_errors(tmp_path):
    rec = colmap.synthetic_reconstruction(num_images=4, num_points=30, noise=0.5)
    with pytest.raises(ValueError, match="soft_l1"):
        colmap.bundle_adjust(rec, loss="soft_l1")
    with pytest.raises(ValueError, match="'loss' must be one of"):
        colmap.bundle_adjust(rec, loss="tukey")
    with pytest.raises(ValueError, match="'gauge'"):
        colmap.bundle_adjust(rec, gauge="three_points")
    with pytest.raises(ValueError, match="'solver'"):
        colmap.bundle_adjust(rec, solver="cholmod")
    with pytest.raises(ValueError, match=r"constant_image_ids.*\[99\]"):
        colmap.bundle_adjust(rec, constant_image_ids=[99])
    with pytest.raises(TypeError, match="'refine_points3D' must be a bool"):
        colmap.bundle_adjust(rec, refine_points3D=1)
    with pytest.raises(TypeError, match="must be a Reconstruction"):
        colmap.bundle_adjust("sparse/0")
    with pytest.raises(TypeError, match="unexpected keyword"):
        colmap.bundle_adjust(rec, max_num_iterations=5)
    _, path = _dataset("SIMPLE_RADIAL", tmp_path, cameras_per_rig=2)
    with pytest.raises(NotImplementedError, match="rigs of several sensors"):
        colmap.bundle_adjust(colmap.read_model(path))
    (tmp_path / "txt").mkdir()
    pycolmap.Reconstruction(path).write_text(str(tmp_path / "txt"))
    with pytest.raises(NotImplementedError, match="rigs of several sensors"):
        colmap.bundle_adjust(colmap.read_model(tmp_path / "txt"))


def test_a_text_model_is_adjusted_and_written_back_as_text(tmp_path):
    """The frames of a .txt model get the adjusted poses too: pycolmap reads the result with our error."""
    reference, _ = _dataset("OPENCV", tmp_path, seed=6)
    (tmp_path / "txt").mkdir()
    reference.write_text(str(tmp_path / "txt"))
    result = colmap.bundle_adjust(colmap.read_model(tmp_path / "txt"))
    assert result.converged
    out = tmp_path / "out"
    out.mkdir()
    colmap.write_model(result.reconstruction, out, format="txt")
    again = pycolmap.Reconstruction(str(out))
    again.update_point_3d_errors()
    assert math.isclose(
        again.compute_mean_reprojection_error(), float(result.reconstruction.errors.mean()), rel_tol=1e-6
    )


def test_a_camera_missing_from_the_model_is_named():
    rec = colmap.synthetic_reconstruction(num_images=4, num_points=30, noise=0.5)
    rec.image_camera_ids = rec.image_camera_ids.clone()
    rec.image_camera_ids[2] = 7
    with pytest.raises(ValueError, match=r"cameras that are not in the reconstruction: \[7\]"):
        colmap.bundle_adjust(rec)


def test_options_reach_the_solver():
    rec = colmap.synthetic_reconstruction(num_images=5, num_points=40, noise=0.5, seed=2)
    seen = []
    result = colmap.bundle_adjust(rec, max_iterations=2, callback=seen.append)
    assert result.status_name == "MAX_ITERATIONS" and result.iterations == 3 == len(seen)


def test_quaternions_round_trip_through_angle_axis():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(1000, 4, generator=g, dtype=torch.float64)
    q = torch.cat(
        [q, torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [1e-9, 0, 0, 1.0], [1.0, 1e-12, 0, 0]], dtype=torch.float64)]
    )
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    omega = colmap._quaternion_to_angle_axis(q)
    back = colmap.rotation_matrix_to_quaternion(colmap._rotation(omega))
    same = torch.minimum((back - q).abs().amax(-1), (back + q).abs().amax(-1))  # q and -q at angle pi
    assert float(same.max()) < 1e-14
    R = colmap.quaternion_to_rotation_matrix(q)
    assert float((colmap.rotation_matrix_to_quaternion(R) - q).abs().max()) < 1e-15 * 4 or float(same.max()) < 1e-14


# --- the shared unknowns of torch_imgeom.ba ---------------------------------------------------------


@pytest.fixture(scope="module")
def bal_problem():
    problem, _ = synthetic_problem(num_cameras=6, num_points=120, seed=1, noise=0.5)
    return problem


TIGHT = {"function_tolerance": 0.0, "gradient_tolerance": 1e-10, "parameter_tolerance": 0.0}


def test_shared_unknowns_take_the_block_layout_s_steps(bal_problem):
    """One camera fixed by fixed_parameters is the block layout's fixed_cameras=[0], mapped: the same
    dense steps; the iterative solver's preconditioner has COLMAP's blocks (rotation, translation,
    intrinsics) instead of one 9 x 9 block per camera, so only its solution is the same."""
    p = bal_problem
    args = (p.cameras, p.points, p.camera_index, p.point_index, p.observations)
    fixed = torch.zeros_like(p.cameras, dtype=torch.bool)
    fixed[0] = True
    blocks = bundle_adjust(*args, fixed_cameras=[0], max_iterations=4, **TIGHT)
    mapped = bundle_adjust(*args, fixed_parameters=fixed, max_iterations=4, **TIGHT)
    assert mapped.num_parameters == blocks.num_parameters
    for a, b in zip(blocks.history, mapped.history, strict=True):
        assert math.isclose(a.cost, b.cost, rel_tol=1e-10), (a, b)
        assert a.trust_region_radius == b.trust_region_radius
    solved = bundle_adjust(*args, fixed_cameras=[0], **TIGHT)
    for solver in ("dense_schur", "iterative_schur"):
        mapped = bundle_adjust(*args, fixed_parameters=fixed, solver=solver, **TIGHT)
        assert mapped.converged
        assert math.isclose(mapped.final_cost, solved.final_cost, rel_tol=1e-9)
        # one fixed camera leaves the scale free: compare what the gauge does not move
        ours = project_points_bal(mapped.cameras[p.camera_index], mapped.points[p.point_index])
        theirs = project_points_bal(solved.cameras[p.camera_index], solved.points[p.point_index])
        assert float((ours - theirs).abs().max()) < 1e-4


@pytest.mark.parametrize("solver", ["dense_schur", "iterative_schur"])
def test_shared_intrinsics_reach_a_stationary_point(bal_problem, solver):
    p = bal_problem
    C = p.cameras.shape[0]
    start = p.cameras.clone()
    group = torch.tensor([0, 0, 0, 1, 1, 1])
    start[:, 6:] = start[group * 3, 6:]  # the first camera of each group lends its intrinsics
    fixed = torch.zeros_like(start, dtype=torch.bool)
    fixed[:, 7] = True  # k1 held in every camera
    result = bundle_adjust(
        start,
        p.points,
        p.camera_index,
        p.point_index,
        p.observations,
        fixed_cameras=[0],
        shared_intrinsics=group,
        fixed_parameters=fixed,
        solver=solver,
        **TIGHT,
    )
    assert result.converged
    assert result.num_parameters == 5 * 6 + 2 * 2 + 3 * p.points.shape[0]
    refined = result.cameras
    assert torch.equal(refined[:, 7], start[:, 7]) and torch.equal(refined[0, :6], start[0, :6])
    assert torch.equal(refined[:3, 6:], refined[[0], 6:].expand(3, 3))
    assert torch.equal(refined[3:, 6:], refined[[3], 6:].expand(3, 3))
    # the gradient of the cost in the shared parameters is zero
    intrinsics = refined[[0, 3], 6:].clone().requires_grad_()
    poses = refined[:, :6].clone().requires_grad_()
    points = result.points.clone().requires_grad_()
    full = torch.cat([poses, intrinsics[group]], -1)
    r = project_points_bal(full[p.camera_index], points[p.point_index]) - p.observations
    cost = 0.5 * (r**2).sum()
    cost.backward()
    assert math.isclose(float(cost.detach()), result.final_cost, rel_tol=1e-12)
    assert float(intrinsics.grad[:, [0, 2]].abs().max()) < 1e-5 * C
    assert float(poses.grad[1:].abs().max()) < 1e-5 and float(points.grad.abs().max()) < 1e-5


def test_shared_unknowns_bad_input(bal_problem):
    p = bal_problem
    args = (p.cameras, p.points, p.camera_index, p.point_index, p.observations)
    C = p.cameras.shape[0]
    with pytest.raises(ValueError, match=r"share intrinsics .* differ"):
        bundle_adjust(*args, shared_intrinsics=torch.zeros(C, dtype=torch.int64))
    with pytest.raises(TypeError, match=r"'shared_intrinsics' must be an int64 tensor, got torch\.float32"):
        bundle_adjust(*args, shared_intrinsics=torch.zeros(C))
    with pytest.raises(ValueError, match=rf"'shared_intrinsics' must have shape \({C},\)"):
        bundle_adjust(*args, shared_intrinsics=torch.zeros(C + 1, dtype=torch.int64))
    with pytest.raises(TypeError, match="'fixed_parameters' must be a bool tensor"):
        bundle_adjust(*args, fixed_parameters=torch.zeros(C, 9))
    with pytest.raises(ValueError, match=rf"'fixed_parameters' must have shape \({C}, 9\)"):
        bundle_adjust(*args, fixed_parameters=torch.zeros(C, 6, dtype=torch.bool))
    same = p.cameras.clone()
    same[:, 6:] = same[0, 6:]
    fixed = torch.zeros(C, 9, dtype=torch.bool)
    fixed[1, 6] = True
    with pytest.raises(ValueError, match="fixes different intrinsics"):
        bundle_adjust(same, *args[1:], shared_intrinsics=torch.zeros(C, dtype=torch.int64), fixed_parameters=fixed)
    with pytest.raises(ValueError, match="has no intrinsics"):
        bundle_adjust(
            same[:, :6], *args[1:], camera_model="normalized", shared_intrinsics=torch.zeros(C, dtype=torch.int64)
        )
    with pytest.raises(NotImplementedError, match="gradients through the solution"):
        bundle_adjust(
            p.cameras.clone().requires_grad_(), *args[1:], fixed_parameters=torch.zeros(C, 9, dtype=torch.bool)
        )
    result = bundle_adjust(*args, fixed_parameters=torch.zeros(C, 9, dtype=torch.bool), max_iterations=2)
    with pytest.raises(NotImplementedError, match="covariance"):
        result.covariance()


def test_the_example_adjusts_the_shipped_model_as_pycolmap_does(tmp_path, capsys):
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "examples"))
    import colmap_bundle_adjustment as example

    summary = _pycolmap_adjust(pycolmap.Reconstruction(str(example.DEFAULT)))
    plot = tmp_path / "errors.png"
    assert example.main(["--out", str(tmp_path / "out"), "--plot", str(plot), "--quiet"]) == 0
    out = capsys.readouterr().out
    final = float(out.split("final cost: ")[1].split()[0])
    assert abs(final - summary.final_cost) <= 1e-9 * summary.final_cost
    assert out.startswith("colmap-synthetic: 2 camera(s) SIMPLE_RADIAL, 20 images, 300 points")
    assert "GRADIENT_TOLERANCE" in out and plot.stat().st_size > 10_000
    written = pycolmap.Reconstruction(str(tmp_path / "out"))
    before, after = (float(v) for v in out.split("mean reprojection error: ")[1].split(" px")[0].split(" -> "))
    assert after < 0.1 * before
    assert math.isclose(written.compute_mean_reprojection_error(), after, rel_tol=0.05)  # point means vs all
    # perturbed points: the same minimum again, and a status that is not convergence fails the run
    assert example.main(["--perturb", "0.05", "--quiet"]) == 0
    assert abs(float(capsys.readouterr().out.split("final cost: ")[1].split()[0]) - final) <= 1e-6 * final
    assert example.main(["--max-iterations", "1", "--quiet"]) == 1
    assert "MAX_ITERATIONS" in capsys.readouterr().out


@pytest.mark.parametrize("solver", ["dense_schur", "sparse_schur", "iterative_schur"])
def test_every_camera_parameter_fixed_is_a_points_only_problem(bal_problem, solver):
    """No free camera column at all (found by a hostile call: the blocks had 0 columns and the kernels
    refused them): the points alone are refined, as with every camera in fixed_cameras."""
    p = bal_problem
    C = p.cameras.shape[0]
    args = (p.cameras, p.points, p.camera_index, p.point_index, p.observations)
    mapped = bundle_adjust(*args, fixed_parameters=torch.ones(C, 9, dtype=torch.bool), solver=solver, **TIGHT)
    blocks = bundle_adjust(*args, fixed_cameras=list(range(C)), solver=solver, **TIGHT)
    assert torch.equal(mapped.cameras, p.cameras) and mapped.num_parameters == 3 * p.points.shape[0]
    assert math.isclose(mapped.final_cost, blocks.final_cost, rel_tol=1e-10)
    rec = colmap.synthetic_reconstruction(num_images=4, num_points=30, noise=0.5)
    points_only = colmap.bundle_adjust(
        rec, refine_rig_from_world=False, refine_focal_length=False, refine_extra_params=False, solver=solver
    )
    assert points_only.converged and torch.equal(points_only.reconstruction.translations, rec.translations)


@pytest.mark.parametrize("solver", ["dense_schur", "sparse_schur"])
def test_solves_on_several_threads_at_once_give_one_at_a_time_bits(tmp_path, solver):
    """Each solve owns the matrices it reuses from step to step (linear.Workspace): solves of two
    models running on threads at once end where each ends alone, bit for bit, and a second solve
    of one model repeats the first."""
    import threading

    models = [colmap.read_model(_dataset(name, tmp_path)[1]) for name in ("SIMPLE_RADIAL", "OPENCV")]
    alone = [colmap.bundle_adjust(rec, solver=solver) for rec in models]
    together: list = [None, None]

    def run(k: int) -> None:
        together[k] = colmap.bundle_adjust(models[k], solver=solver)

    threads = [threading.Thread(target=run, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    again = colmap.bundle_adjust(models[0], solver=solver)
    for a, b in [*zip(alone, together, strict=True), (alone[0], again)]:
        assert a.iterations == b.iterations and a.final_cost == b.final_cost
        assert torch.equal(a.reconstruction.points3D, b.reconstruction.points3D)
        assert torch.equal(a.reconstruction.translations, b.reconstruction.translations)
        assert torch.equal(a.reconstruction.cameras[1].params, b.reconstruction.cameras[1].params)


def _dense_selection(column_unknown: torch.Tensor, size: int) -> torch.Tensor:
    """M ``(Cf * nc, size)``: camera column -> its unknown (a row of zeros for a constant one)."""
    flat = column_unknown.reshape(-1)
    M = torch.zeros(flat.numel(), size, dtype=torch.float64)
    kept = (flat >= 0).nonzero().squeeze(-1)
    M[kept, flat[kept]] = 1.0
    return M


@pytest.mark.parametrize("numbering", ["colmap", "reversed", "shuffled", "identity"])
def test_reduce_is_m_transpose_s_m_plus_damping(numbering):
    """SharedUnknowns.reduce's lower triangle (all the dense solver reads) is M^T S M + D^2 for
    S given as the kernels give it (lower blocks, whole diagonal blocks, zeros above), whatever
    the unknowns' numbering: COLMAP's (poses in order, then intrinsics: only the intrinsics'
    columns completed), reversed or shuffled (every column completed), or the identity."""
    from torch_imgeom.ba.linear import Normals
    from torch_imgeom.ba.unknowns import SharedUnknowns

    g = torch.Generator().manual_seed(3)
    Cf, nc = 5, 8  # a pose (6) and two intrinsics shared by cameras {0, 1, 2} and {3, 4}
    column_unknown = torch.full((Cf, nc), -1, dtype=torch.int64)
    column_unknown[:, :6] = torch.arange(Cf * 6).reshape(Cf, 6)
    column_unknown[:, 6:] = Cf * 6 + torch.tensor([[0, 1]] * 3 + [[2, 3]] * 2)
    column_unknown[0, :6] = -1  # a fixed camera, and one fixed coordinate
    column_unknown[1, 4] = -1
    kept = column_unknown >= 0
    _, column_unknown[kept] = torch.unique(column_unknown[kept], return_inverse=True)
    size = int(column_unknown.max()) + 1
    if numbering == "identity":
        column_unknown = torch.arange(Cf * nc).reshape(Cf, nc)
        size = Cf * nc
    elif numbering != "colmap":
        order = torch.arange(size - 1, -1, -1) if numbering == "reversed" else torch.randperm(size, generator=g)
        column_unknown = torch.where(column_unknown >= 0, order[column_unknown.clamp(min=0)], -1)
    reducer = SharedUnknowns(column_unknown, torch.zeros(size, dtype=torch.int64), torch.zeros(0, dtype=torch.int64),
                             torch.arange(nc))  # fmt: skip
    assert reducer.late == {"colmap": Cf * 6 - 7, "reversed": 0, "identity": size}.get(numbering, reducer.late)
    A = torch.randn(Cf * nc, Cf * nc, generator=g, dtype=torch.float64)
    full = A @ A.T
    kernel_S = full.clone()  # the kernels' S: lower blocks and whole diagonal blocks, zeros above
    block = torch.arange(Cf * nc) // nc
    kernel_S[block[:, None] < block[None, :]] = 0.0
    camera_blocks = torch.stack([full[k * nc : (k + 1) * nc, k * nc : (k + 1) * nc] for k in range(Cf)])
    damping = torch.rand(size, generator=g, dtype=torch.float64)
    normals = Normals(kernel_S, torch.zeros(Cf * nc, dtype=torch.float64), camera_blocks, camera_blocks,
                      torch.zeros(0, 3, 3), torch.zeros(0, 3))  # fmt: skip
    for _ in range(2):  # the second step reuses the workspace
        reduced, _ = reducer.reduce(normals, damping, preconditioner=False)
        M = _dense_selection(column_unknown, size)
        expected = M.T @ full @ M + torch.diag(damping)
        torch.testing.assert_close(reduced.S.tril(), expected.tril(), rtol=1e-13, atol=1e-12)


# --- the posed C++ kernels of ColmapCamera (csrc/ba_camera_kernels.cpp) -------------------------


def _posed_inputs(name: str, dtype: torch.dtype, n: int = 203, seed: int = 3):
    """Camera rows (w, t, params) and world points whose camera-frame points are the model's own
    samples (every model's domain, random distortion), plus a few behind the camera (nan pixels)."""
    from torch_imgeom._op import sample_inputs

    model = cameras.model(name)
    params, in_camera = sample_inputs(model.project_op, (n,), torch.float64, seed=seed)
    g = torch.Generator().manual_seed(seed)
    w = 0.4 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    t = 0.2 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    in_camera[::50] *= -1.0
    R = torch_imgeom.angle_axis_to_rotation_matrix(w)
    X = ((in_camera - t).unsqueeze(-2) @ R).squeeze(-2)  # R^T (P - t)
    return torch.cat([w, t, params], -1).to(dtype), X.to(dtype)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="needs the C++ extension")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
def test_the_posed_kernels_equal_the_composed_ops_for_every_model(dtype):
    """ColmapCamera's one-pass kernel against the library's ops chained (its reference): values and
    both Jacobians for every model, per-observation cameras and one camera for all points, nan in
    the same places; the kernel runs where nothing needs derivatives, the ops where something does."""
    tol = 64 * torch.finfo(dtype).eps
    with_nan = 0  # cases with points behind the camera that the model cannot project
    for name in cameras.CPP_MODELS:
        camera = ColmapCamera(name)
        rows, X = _posed_inputs(name, dtype)
        for rows_used in (rows, rows[:1]):
            assert camera._posed(rows_used, X, "_jacobians") is not None
            fused = camera.project_jacobians(rows_used, X)
            composed = camera.composed_project_jacobians(rows_used.expand(X.shape[0], -1), X)
            assert [r.shape for r in fused] == [r.shape for r in composed]
            for what, a, b in zip(("x", "J_camera", "J_X"), fused, composed, strict=True):
                torch.testing.assert_close(
                    a, b, rtol=tol, atol=tol * float(b.nan_to_num().abs().max()), equal_nan=True, msg=f"{name} {what}"
                )
            value = camera.project(rows_used, X)
            torch.testing.assert_close(value, composed[0], rtol=tol, atol=0.0, equal_nan=True, msg=f"{name} value")
            with_nan += int(bool(fused[0].isnan().any()))
    assert with_nan >= 20  # most models have no pixel behind the camera (the division models do)
    # where derivatives are needed the composed ops run, and carry them
    rows, X = (x[1:50] for x in _posed_inputs("OPENCV", dtype))  # (all in front of the camera)
    rows.requires_grad_(True)
    camera = ColmapCamera("OPENCV")
    assert camera._posed(rows, X, "") is None
    camera.project(rows, X).sum().backward()
    assert rows.grad is not None and torch.isfinite(rows.grad).all() and rows.grad.abs().sum() > 0


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="needs the C++ extension")
def test_the_posed_raw_op_rejects_a_camera_row_of_the_wrong_size():
    rows, X = _posed_inputs("SIMPLE_RADIAL", torch.float64)
    with pytest.raises((ValueError, RuntimeError), match=r"camera"):
        torch.ops.torch_imgeom.ba_project_simple_radial_jacobians(rows[:, :9], X)


@pytest.mark.skipif(not torch_imgeom.has_cpp_extension(), reason="needs the C++ extension")
def test_the_posed_kernels_take_strided_empty_and_threaded_batches():
    """Strided camera rows and points give the contiguous result bit for bit, an empty batch empty
    results of the right shapes, and 1 or 2 threads the same bits."""
    threads = torch.get_num_threads()
    try:
        for name in ("OPENCV", "FOV", "EQUIRECTANGULAR"):
            camera = ColmapCamera(name)
            rows, X = _posed_inputs(name, torch.float64)
            wide = torch.zeros(rows.shape[0], 2 * rows.shape[1], dtype=rows.dtype)
            wide[:, ::2] = rows
            strided_rows, strided_X = wide[:, ::2], X.t().contiguous().t()
            assert not strided_rows.is_contiguous() and not strided_X.is_contiguous()
            for a, b in zip(
                camera.project_jacobians(strided_rows, strided_X), camera.project_jacobians(rows, X), strict=True
            ):
                assert torch.equal(a.nan_to_num(), b.nan_to_num()) and torch.equal(a.isnan(), b.isnan()), name
            empty = camera.project_jacobians(rows[:0], X[:0])
            assert [r.shape for r in empty] == [(0, 2), (0, 2, camera.num_params), (0, 2, 3)]
            many_rows, many_X = rows.repeat(100, 1), X.repeat(100, 1)  # above the parallel grain
            results = []
            for n in (1, 2):
                torch.set_num_threads(n)
                results.append(camera.project_jacobians(many_rows, many_X))
            for a, b in zip(*results, strict=True):
                assert torch.equal(a.nan_to_num(), b.nan_to_num()), name
    finally:
        torch.set_num_threads(threads)
