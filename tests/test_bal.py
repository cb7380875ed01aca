"""The BAL loader, camera model, and poses-only refinement against Ceres's reference costs."""

import hashlib
import pathlib
import sys

import pytest
import torch

from torch_imgeom.bal import bal_cost, bal_project, bal_project_jacobians, load_bal, parse_bal, pose_batch

DATA = pathlib.Path(__file__).resolve().parents[1] / "examples" / "data"
sys.path.insert(0, str(DATA.parent))

from bal_pose_refinement import refine_bal_poses  # noqa: E402

# From examples/data/README.md (Ceres 2.2.0): file -> (sha256, initial cost, poses-only converged cost).
REFERENCE = {
    "problem-49-7776-pre.txt": (
        "96ca2845519d89d0727953d983427ab38a42c54991cd4d73e46a4221da3c61b4",
        8.509124607e05,
        1.899117890e05,
    ),
    "bal-ladybug-problem-49-7776-pre-shrink-1800.txt": (
        "8e98e29a9eee9ff0b85e733821620490448a16dd04f57f7323ab4f4ba1e4653c",
        2.345197986e05,
        2.736155787e04,
    ),
    "dubrovnik-3-7-pre.txt": (
        "e16143478ff45b9e2dd151b2b153fa494455c2355a8381f68169ffa0f9be3fbc",
        2.764219984e03,
        1.313703322e02,
    ),
}

TINY = "2 2 3\n0 0 1.0 2.0\n1 0 3.0 4.0\n1 1 5.0 6.0\n" + "0.1 0 0 0 0 0 500 0 0\n" * 2 + "0 0 -5\n1 1 -6\n"


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_shipped_files_are_intact_and_initial_cost_matches_readme(name):
    sha, initial, _ = REFERENCE[name]
    path = DATA / name
    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha
    assert sha in (DATA / "README.md").read_text()
    cost = float(bal_cost(load_bal(path)))
    assert abs(cost / initial - 1.0) < 1e-9


@pytest.mark.parametrize("name", ["dubrovnik-3-7-pre.txt", "bal-ladybug-problem-49-7776-pre-shrink-1800.txt"])
def test_poses_only_refinement_reaches_ceres_cost(name):
    _, initial, converged = REFERENCE[name]
    problem, _, result, _ = refine_bal_poses(DATA / name)
    assert result.converged.all(), result.status_names()
    assert abs(float(result.initial_cost.sum()) / initial - 1.0) < 1e-9
    assert abs(float(result.final_cost.sum()) / converged - 1.0) < 1e-6
    # The per-camera costs add up to the cost of the refined cameras over all observations.
    cameras = torch.cat([result.x, problem.cameras[:, 6:]], dim=-1)
    torch.testing.assert_close(bal_cost(problem, cameras), result.final_cost.sum(), atol=0, rtol=1e-12)


def test_parse_small_file_and_pose_batch():
    problem = parse_bal(TINY)
    assert (problem.num_cameras, problem.num_points, problem.num_observations) == (2, 2, 3)
    assert problem.camera_index.tolist() == [0, 1, 1] and problem.point_index.tolist() == [0, 0, 1]
    assert problem.cameras.dtype == torch.float64 and problem.camera_index.dtype == torch.int64
    batch = pose_batch(problem)
    assert batch.mask.tolist() == [[True, False], [True, True]]
    assert batch.points[1].tolist() == [[0.0, 0.0, -5.0], [1.0, 1.0, -6.0]]
    assert batch.observations[1].tolist() == [[3.0, 4.0], [5.0, 6.0]]
    assert batch.intrinsics.tolist() == [[500.0, 0.0, 0.0]] * 2
    assert parse_bal(TINY, dtype=torch.float32).points.dtype == torch.float32


def test_blank_lines_and_missing_final_newline_are_fine():
    spaced = TINY.replace("\n0.1", "\n\n0.1", 1).replace("\n0 0 -5", "\n\n0 0 -5").rstrip("\n")
    a, b = parse_bal(TINY), parse_bal(spaced)
    assert torch.equal(a.cameras, b.cameras) and torch.equal(a.points, b.points)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r"truncated: expected a header"),
        ("2 2\n", r"truncated: expected a header"),
        ("2 x 3\n", r"the header counts must be integers, got 'x' at token 1"),
        ("0 2 3\n", r"header counts must be positive, got 0 2 3"),
        (TINY.rstrip().rsplit(" ", 1)[0], r"truncated: header 2 2 3 needs 39 tokens, got 38 \(ends in point 1 of 2\)"),
        ("2 2 3\n0 0 1.0 2.0\n1 0", r"needs 39 tokens, got 9 \(ends in observation 1 of 3\)"),
        (TINY + "7 8 9\n", r"3 tokens of trailing data after the 39 that header 2 2 3 needs"),
        (TINY.replace("1 1 5.0", "2 1 5.0"), r"observation 2 has camera index 2, expected 0..1"),
        (TINY.replace("1 1 5.0", "1 -1 5.0"), r"observation 2 has point index -1, expected 0..1"),
        (TINY.replace("1 0 3.0", "1.5 0 3.0"), r"camera indices must be integers, got '1.5' at token 7"),
        (TINY.replace("3.0 4.0", "3.0 abc"), r"observations must be numbers, got 'abc' at token 10"),
        (TINY.replace("500", "nan", 1), r"camera parameters contain non-finite values"),
    ],
)
def test_malformed_files_are_rejected_clearly(text, match):
    with pytest.raises(ValueError, match=match):
        parse_bal(text)


def test_load_names_the_file(tmp_path):
    path = tmp_path / "broken.txt"
    path.write_text("1 1 1\n0 3 1 1\n0 0 0 0 0 0 1 0 0\n0 0 -1\n")
    with pytest.raises(ValueError, match=r"broken.txt: observation 0 has point index 3, expected 0..0"):
        load_bal(path)


def test_camera_model_and_jacobians_match_autograd():
    problem = load_bal(DATA / "dubrovnik-3-7-pre.txt")
    cameras = problem.cameras[problem.camera_index]
    X = problem.points[problem.point_index]
    predicted, J_w, J_t = bal_project_jacobians(cameras, X)
    torch.testing.assert_close(predicted, bal_project(cameras, X), atol=1e-12, rtol=0)
    # The model written out, independently of the library: P = R X + t, p = -P/P.z, f d p.
    w1, w2, w3 = cameras[:, 0], cameras[:, 1], cameras[:, 2]
    zero = torch.zeros_like(w1)
    K = torch.stack([zero, -w3, w2, w3, zero, -w1, -w2, w1, zero], -1).reshape(-1, 3, 3)
    R = torch.linalg.matrix_exp(K)
    P = (R @ X.unsqueeze(-1)).squeeze(-1) + cameras[:, 3:6]
    p = -P[:, :2] / P[:, 2:]
    r2 = (p * p).sum(-1, keepdim=True)
    expected = cameras[:, 6:7] * (1 + cameras[:, 7:8] * r2 + cameras[:, 8:9] * r2 * r2) * p
    torch.testing.assert_close(predicted, expected, atol=1e-9, rtol=1e-12)

    def one(pose, intrinsics, point):
        return bal_project(torch.cat([pose, intrinsics]), point)

    J = torch.func.vmap(torch.func.jacrev(one))(cameras[:, :6], cameras[:, 6:], X)
    torch.testing.assert_close(torch.cat([J_w, J_t], -1), J, atol=1e-9, rtol=1e-12)


def test_bal_project_validates():
    with pytest.raises(
        ValueError, match=r"project_points_bal: argument 'camera' must have shape \(\*, 9\), got \(8,\)"
    ):
        bal_project(torch.zeros(8), torch.zeros(3))
