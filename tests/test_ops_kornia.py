"""Values against kornia where kornia has the same thing.

kornia's dehomogenization guards |w| <= eps (1e-8) by returning the point unscaled; the
samples here keep w far from that, where it divides exactly like ours.
"""

from __future__ import annotations

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, convert_points_from_homogeneous
from kornia.geometry.linalg import transform_points
from op_data import CASES_BY_NAME, F64, assert_close_scaled, eps, sample

import torch_imgeom

KORNIA_BATCHES = [(1,), (7,), (3, 4, 5)]


def tol(dtype):
    return 32 * eps(dtype)


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("batch", KORNIA_BATCHES, ids=lambda b: "batch" + "x".join(map(str, b)))
def test_rotation_matrix_and_rotate_match_kornia(dtype, batch):
    omega, v = sample(CASES_BY_NAME["rotate_angle_axis"], batch, dtype, seed=40)
    # include small angles on kornia's Taylor branch and its switch (theta^2 = 1e-6)
    omega = omega.clone()
    omega.view(-1, 3)[0] = torch.tensor([1e-4, -2e-4, 5e-5], dtype=dtype)
    omega.view(-1, 3)[-1] = torch.tensor([0.0, 0.0, 0.0], dtype=dtype)
    R = torch_imgeom.angle_axis_to_rotation_matrix(omega)
    R_k = axis_angle_to_rotation_matrix(omega.to(F64))
    assert_close_scaled(R, R_k, tol(dtype), "R vs kornia")
    rotated = torch_imgeom.rotate_angle_axis(omega, v)
    assert_close_scaled(rotated, (R_k @ v.to(F64).unsqueeze(-1)).squeeze(-1), tol(dtype), "rotate vs kornia")


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize("batch", KORNIA_BATCHES, ids=lambda b: "batch" + "x".join(map(str, b)))
def test_dehomogenization_matches_convert_points_from_homogeneous(dtype, batch):
    P, X = sample(CASES_BY_NAME["project_points"], batch, dtype, seed=41)
    expected = convert_points_from_homogeneous((P.to(F64) @ X.to(F64).unsqueeze(-1)).squeeze(-1))
    assert_close_scaled(torch_imgeom.project_points(P, X), expected, tol(dtype), "project_points")
    # with P = [I | 0] projection is exactly dehomogenization of (X, Y, Z)
    I34 = torch.eye(3, 4, dtype=dtype)
    assert_close_scaled(
        torch_imgeom.project_points(I34, X), convert_points_from_homogeneous(X[..., :3].to(F64)), tol(dtype), "dehom"
    )
    _, x = sample(CASES_BY_NAME["apply_homography"], batch, dtype, seed=42)
    assert_close_scaled(
        torch_imgeom.apply_homography(torch.eye(3, dtype=dtype), x),
        convert_points_from_homogeneous(x.to(F64)),
        tol(dtype),
        "apply_homography(I)",
    )


@pytest.mark.usefixtures("backend")
@pytest.mark.parametrize(("B", "N"), [(1, 1), (4, 9), (2, 0)])
def test_homography_and_affine_match_transform_points(dtype, B, N):
    gen = torch.Generator().manual_seed(43)
    H = torch.eye(3, dtype=F64) + 0.05 * torch.randn(B, 3, 3, generator=gen, dtype=F64)
    pts = torch.rand(B, N, 2, generator=gen, dtype=F64) * 2 - 1
    H, pts = H.to(dtype), pts.to(dtype)
    ones = torch.ones(B, N, 1, dtype=dtype)
    out = torch_imgeom.apply_homography(H.unsqueeze(1), torch.cat([pts, ones], dim=-1))  # one H, many points
    assert out.shape == (B, N, 2)
    assert_close_scaled(out, transform_points(H.to(F64), pts.to(F64)), tol(dtype), "homography")
    # affine map of 3D points: transform_points with [[A, t], [0, 1]]
    A = torch.randn(B, 3, 3, generator=gen, dtype=F64)
    t = torch.randn(B, 3, generator=gen, dtype=F64)
    v = torch.randn(B, N, 3, generator=gen, dtype=F64)
    T = torch.eye(4, dtype=F64).repeat(B, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = A, t
    out = torch_imgeom.affine_transform(A.to(dtype).unsqueeze(1), t.to(dtype).unsqueeze(1), v.to(dtype))
    assert out.shape == (B, N, 3)
    scale = 1 + A.abs().sum(-1).amax() * v.abs().amax() if N else 1.0
    assert_close_scaled(out, transform_points(T, v.to(dtype).to(F64)), tol(dtype) * float(scale), "affine")


@pytest.mark.usefixtures("backend")
def test_normalized_projection_matches_kornia_pipeline(dtype):
    omega, t, X = sample(CASES_BY_NAME["project_points_normalized"], [(3, 1), (3, 1), (3, 6)], dtype, seed=44)
    R = axis_angle_to_rotation_matrix(omega.to(F64).squeeze(1))  # (3, 3, 3)
    T = torch.eye(4, dtype=F64).repeat(3, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t.to(F64).squeeze(1)
    expected = convert_points_from_homogeneous(transform_points(T, X.to(F64)))
    out = torch_imgeom.project_points_normalized(omega, t, X)
    assert out.shape == (3, 6, 2)
    assert_close_scaled(out, expected, tol(dtype), "project_points_normalized")
