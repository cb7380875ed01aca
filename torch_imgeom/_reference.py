"""Plain-autograd reference implementations, independent of the analytic formulas.

They are written differently on purpose (matrix exponentials instead of Rodrigues,
``torch.sinc`` instead of the series) so that agreement means something. Used by
``torch_imgeom.verify`` and the tests; not public API.
"""

from __future__ import annotations

import math

import torch


def skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    rows = [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)]
    return torch.stack(rows, -2)


def sinc(x: torch.Tensor) -> torch.Tensor:
    """sinc(x) = integral_0^1 cos(x t) dt by 24-point Gauss-Legendre for |x| < 4 (no
    cancellation in it or its derivatives), sin(x)/x beyond (well conditioned there)."""
    import numpy as np

    nodes, weights = np.polynomial.legendre.leggauss(24)
    t = torch.as_tensor((nodes + 1) / 2, dtype=x.dtype, device=x.device)
    w = torch.as_tensor(weights / 2, dtype=x.dtype, device=x.device)
    near = x.abs() < 4
    x_near = torch.where(near, x, torch.zeros_like(x))
    x_far = torch.where(near, torch.full_like(x, 4.0), x)
    quadrature = (torch.cos(x_near.unsqueeze(-1) * t) * w).sum(-1)
    return torch.where(near, quadrature, torch.sin(x_far) / x_far)


def rotation_matrix(omega: torch.Tensor) -> torch.Tensor:
    return torch.linalg.matrix_exp(skew(omega))


def rotate_angle_axis(omega: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (rotation_matrix(omega) @ v.unsqueeze(-1)).squeeze(-1)


def dehomogenize(h: torch.Tensor) -> torch.Tensor:
    return h[..., :-1] / h[..., -1:]


def project_points(P: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    return dehomogenize((P @ X.unsqueeze(-1)).squeeze(-1))


def apply_homography(H: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return dehomogenize((H @ x.unsqueeze(-1)).squeeze(-1))


def affine_transform(A: torch.Tensor, t: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (A @ v.unsqueeze(-1)).squeeze(-1) + t


def vector_norm(v: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(v, dim=-1)


def project_points_normalized(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    return dehomogenize(rotate_angle_axis(omega, X) + t)


def deparameterize_homogeneous(v: torch.Tensor) -> torch.Tensor:
    """exp of the skew generator [[0, -v^T/2], [v/2, 0]] applied to e_1: the same great
    circle as eq. 5, computed by a matrix exponential."""
    half = 0.5 * v
    zero = torch.zeros_like(v[..., :1])
    top = torch.cat([zero, -half], dim=-1).unsqueeze(-2)
    rest = torch.cat([half.unsqueeze(-1), torch.zeros_like(half.unsqueeze(-1) * half.unsqueeze(-2))], dim=-1)
    gen = torch.cat([top, rest], dim=-2)
    return torch.linalg.matrix_exp(gen)[..., :, 0]


def parameterize_homogeneous(v_bar: torch.Tensor) -> torch.Tensor:
    """Eq. 3 as printed, after scaling to unit norm and a >= 0 (undefined at b = 0)."""
    unit = v_bar / torch.linalg.vector_norm(v_bar, dim=-1, keepdim=True)
    unit = torch.where(unit[..., :1] < 0, -unit, unit)
    a, b = unit[..., 0], unit[..., 1:]
    half = torch.acos(a.clamp(-1.0, 1.0))
    return (2.0 / sinc(half)).unsqueeze(-1) * b


def normalize_homogeneous_parameter(v: torch.Tensor) -> torch.Tensor:
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    k = torch.ceil((n - math.pi) / (2 * math.pi))
    return torch.where(n > math.pi, (1 - 2 * math.pi / n * k) * v, v)


REFERENCES = {
    "sinc": sinc,
    "parameterize_homogeneous": parameterize_homogeneous,
    "deparameterize_homogeneous": deparameterize_homogeneous,
    "normalize_homogeneous_parameter": normalize_homogeneous_parameter,
    "project_points": project_points,
    "affine_transform": affine_transform,
    "vector_norm": vector_norm,
    "rotate_angle_axis": rotate_angle_axis,
    "angle_axis_to_rotation_matrix": rotation_matrix,
    "project_points_normalized": project_points_normalized,
    "apply_homography": apply_homography,
}
