"""Section 6 of the seed: rotation by an angle-axis vector (Rodrigues' formula).

With theta = ||omega|| and the cancellation-free coefficients

    A = sinc(theta),            B = (1 - cos theta) / theta^2,
    C = A'(theta) / theta,      D = B'(theta) / theta,

R(omega) = I + A [omega]_x + B [omega]_x^2 holds for every angle (no small-angle branch:
the series live inside A..D), and eq. 17 becomes, with u = omega x v, w = omega x u,

    dv'/domega = A [-v]_x + u (C omega)^T + w (D omega)^T + B ([omega]_x [-v]_x + [-u]_x).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from . import _reference
from ._checks import Arg
from ._linalg import cross, dot, outer, skew, vee_antisymmetric
from ._op import Edge, Op
from ._series import (
    one_minus_cos_deriv_over_x,
    one_minus_cos_over_sq,
    sinc_deriv_over_x,
    sinc_sq_arg,
    x_minus_sin_over_cube,
)

# --- the math ------------------------------------------------------------------------


def rodrigues_coefficients(omega: torch.Tensor, derivatives: bool = True) -> tuple[torch.Tensor, ...]:
    """(A, B[, C, D]) of the module docstring, each ``(*, 1)``."""
    theta_sq = dot(omega, omega)
    a, b = sinc_sq_arg(theta_sq), one_minus_cos_over_sq(theta_sq)
    if not derivatives:
        return a, b
    return a, b, sinc_deriv_over_x(theta_sq), one_minus_cos_deriv_over_x(theta_sq)


def rotation_matrix_value(omega: torch.Tensor) -> torch.Tensor:
    """R(omega) = I + A K + B K^2, K = [omega]_x, shape ``(*, 3, 3)``."""
    a, b = rodrigues_coefficients(omega, derivatives=False)
    k = skew(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + a.unsqueeze(-1) * k + b.unsqueeze(-1) * (k @ k)


def rotation_and_left_jacobian(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(R(omega), J_l(omega)), each ``(*, 3, 3)``: J_l = I + B K + E K^2 with E = (theta - sin
    theta) / theta^3, the left Jacobian of SO(3), so that d(R v)/domega = -[R v]_x J_l (the
    same matrix as eq. 17, with J_l shared by every v of one omega)."""
    a, b = rodrigues_coefficients(omega, derivatives=False)
    e = x_minus_sin_over_cube(dot(omega, omega))
    k = skew(omega)
    k2 = k @ k
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + a.unsqueeze(-1) * k + b.unsqueeze(-1) * k2, eye + b.unsqueeze(-1) * k + e.unsqueeze(-1) * k2


def rotate_value(omega: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """v' = v + A omega x v + B omega x (omega x v) (eq. 16 without its branch)."""
    a, b = rodrigues_coefficients(omega, derivatives=False)
    u = cross(omega, v)
    return v + a * u + b * cross(omega, u)


def rotate_jacobians(omega: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(v', dv'/domega, dv'/dv), the Jacobians ``(*, 3, 3)`` (eqs. 17 and 18)."""
    a, b, c, d = rodrigues_coefficients(omega)
    u = cross(omega, v)
    w = cross(omega, u)
    value = v + a * u + b * w
    minus_v = skew(-v)
    jac_omega = (
        a.unsqueeze(-1) * minus_v
        + outer(u, c * omega)
        + outer(w, d * omega)
        + b.unsqueeze(-1) * (skew(omega) @ minus_v - skew(u))
    )
    return value, jac_omega, rotation_matrix_value(omega)


def rotate_vjp(
    grad: torch.Tensor, needs: Sequence[bool], omega: torch.Tensor, v: torch.Tensor
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(J_omega^T g, R^T g) without forming either Jacobian."""
    grad_omega = grad_v = None
    if needs[0]:
        a, b, c, d = rodrigues_coefficients(omega)
        u = cross(omega, v)
        w = cross(omega, u)
        grad_omega = (
            a * cross(v, grad)
            + (c * dot(u, grad) + d * dot(w, grad)) * omega
            + b * (cross(u, grad) - cross(v, cross(omega, grad)))
        )
    if needs[1]:
        grad_v = rotate_value(-omega, grad)  # R(omega)^T = R(-omega)
    return grad_omega, grad_v


def _skew_basis(like: torch.Tensor) -> torch.Tensor:
    """[e_k]_x for k = 0, 1, 2, shape ``(3, 3, 3)``."""
    return skew(torch.eye(3, dtype=like.dtype, device=like.device))


def rotation_matrix_jacobians(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(R, dr/domega) with r = vec(R^T) (row by row), the Jacobian ``(*, 9, 3)``.

    dR/domega_k = C omega_k K + A E_k + D omega_k K^2 + B (E_k K + K E_k), E_k = [e_k]_x.
    """
    a, b, c, d = (x.unsqueeze(-1).unsqueeze(-1) for x in rodrigues_coefficients(omega))
    k = skew(omega)
    k2 = k @ k
    e = _skew_basis(omega)
    ks = k.unsqueeze(-3)
    wk = omega.unsqueeze(-1).unsqueeze(-1)  # (*, 3, 1, 1): omega_k per column k
    d_r = c * wk * ks + a * e + d * wk * k2.unsqueeze(-3) + b * (e @ ks + ks @ e)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    value = eye + a.squeeze(-3) * k + b.squeeze(-3) * k2
    return value, d_r.flatten(-2).transpose(-1, -2)


def rotation_matrix_vjp(grad: torch.Tensor, _needs: Sequence[bool], omega: torch.Tensor) -> tuple[torch.Tensor]:
    """sum_ij G_ij dR_ij/domega, using <G, [u]_x> = vee(G) . u."""
    a, b, c, d = rodrigues_coefficients(omega)
    k = skew(omega)
    k2 = k @ k
    g_k = (grad * k).sum(dim=(-2, -1)).unsqueeze(-1)
    g_k2 = (grad * k2).sum(dim=(-2, -1)).unsqueeze(-1)
    kt = k.transpose(-1, -2)
    sym = grad @ kt + kt @ grad
    return ((c * g_k + d * g_k2) * omega + a * vee_antisymmetric(grad) + b * vee_antisymmetric(sym),)


# --- verification data ------------------------------------------------------------------

#: Angles where rotations are hard: 0, tiny, the series switch, pi, 2 pi, huge.
EDGE_ANGLES = (0.0, 1e-12, 1e-8, 1e-4, 0.1, 1.0, math.pi - 1e-6, math.pi, 2 * math.pi, 1e3)


def edge_axis_angles(seed: int) -> torch.Tensor:
    """One angle-axis vector per ``EDGE_ANGLES`` entry, random axes, float32-representable."""
    gen = torch.Generator().manual_seed(seed)
    axes = torch.nn.functional.normalize(torch.randn(len(EDGE_ANGLES), 3, generator=gen, dtype=torch.float64), dim=-1)
    return (axes * torch.tensor(EDGE_ANGLES, dtype=torch.float64).unsqueeze(-1)).float().double()


def _f32(x: torch.Tensor) -> torch.Tensor:
    return x.float().double()


def _normal(gen: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(shape, generator=gen, dtype=torch.float64)


def _reference_rotate(omega: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return _reference.matvec(_reference.rotation_matrix(omega), v)


def _kornia_rotation_matrix(omega: torch.Tensor) -> torch.Tensor:
    import kornia.geometry as kg

    return kg.conversions.axis_angle_to_rotation_matrix(omega)


def _kornia_rotate(omega: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return _reference.matvec(_kornia_rotation_matrix(omega), v)


def _sample_rotate(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    return _normal(gen, *b[0], 3), _normal(gen, *b[1], 3)


def _sample_rotation_matrix(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    return (_normal(gen, *b[0], 3),)


def _edges_rotate() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(60)
    omega = edge_axis_angles(6)
    return (
        Edge("angles 0..1e3", (omega, _f32(_normal(gen, omega.shape[0], 3)))),
        Edge("random", (_f32(_normal(gen, 5, 3)), _f32(_normal(gen, 5, 3)))),
    )


def _edges_rotation_matrix() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(61)
    return (Edge("angles 0..1e3", (edge_axis_angles(7),)), Edge("random", (_f32(_normal(gen, 5, 3)),)))


# --- the ops ----------------------------------------------------------------------------

ROTATE_ANGLE_AXIS = Op(
    name="rotate_angle_axis",
    args=(Arg("omega", (3,)), Arg("v", (3,))),
    out=(3,),
    value=rotate_value,
    vjp=rotate_vjp,
    jacobians=rotate_jacobians,
    reference=_reference_rotate,
    sample=_sample_rotate,
    edges=_edges_rotate(),
    kornia=_kornia_rotate,
    cpp=True,
    jacobians_doc="""Rotation ``exp([omega]_x) v`` and its Jacobians (eqs. 17 and 18).

    Args:
        omega: angle-axis vectors (radians), shape ``(*, 3)``.
        v: shape ``(*, 3)``.

    Returns:
        ``(v', J_omega, J_v)``, the Jacobians ``(*, 3, 3)``; ``J_v = R(omega)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> _, J_omega, _ = jacobians.rotate_angle_axis(torch.zeros(3), torch.tensor([1.0, 0.0, 0.0]))
        >>> J_omega  # [-v]_x at omega = 0
        tensor([[ 0.,  0.,  0.],
                [ 0.,  0.,  1.],
                [ 0., -1.,  0.]])
    """,
)

ANGLE_AXIS_TO_ROTATION_MATRIX = Op(
    name="angle_axis_to_rotation_matrix",
    args=(Arg("omega", (3,)),),
    out=(3, 3),
    value=rotation_matrix_value,
    vjp=rotation_matrix_vjp,
    jacobians=rotation_matrix_jacobians,
    reference=_reference.rotation_matrix,
    sample=_sample_rotation_matrix,
    edges=_edges_rotation_matrix(),
    kornia=_kornia_rotation_matrix,
    cpp=True,
    jacobians_doc="""Rotation matrix and its Jacobian.

    Args:
        omega: angle-axis vectors (radians), shape ``(*, 3)``.

    Returns:
        ``(R, J)``: ``R`` of shape ``(*, 3, 3)``, ``J`` of shape ``(*, 9, 3)`` against
        ``omega``, ``R`` flattened row by row.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> R, J = jacobians.angle_axis_to_rotation_matrix(torch.zeros(3))
        >>> J[:, 2]  # d vec(R^T) / d omega_z at 0: [e_z]_x row by row
        tensor([ 0., -1.,  0.,  1.,  0.,  0.,  0.,  0.,  0.])
    """,
)


def rotate_angle_axis(omega: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate 3-vectors by angle-axis vectors, ``v' = exp([omega]_x) v`` (seed eqs. 15-16).

    The angle is ``||omega||`` in radians, any size (0, 1e-12, pi, 2 pi, 1e3 ...); the axis is
    ``omega / ||omega||``. Accurate to a few ulps at every angle: the small-angle series
    are inside the coefficients, not a first-order branch.

    Args:
        omega: angle-axis vectors (radians), shape ``(*, 3)``.
        v: vectors to rotate, shape ``(*, 3)``.

    Returns:
        Rotated vectors, shape ``(*, 3)`` over the broadcast batch shape.

    Jacobian:
        ``torch_imgeom.jacobians.rotate_angle_axis(omega, v)`` returns
        ``(v', dv'/domega, dv'/dv)``, both ``(*, 3, 3)``; ``dv'/dv = R(omega)`` (eq. 18).

    Example:
        >>> import torch, torch_imgeom
        >>> omega = torch.tensor([0.0, 0.0, torch.pi / 2])
        >>> torch_imgeom.rotate_angle_axis(omega, torch.tensor([1.0, 2.0, 3.0]))
        tensor([-2.0000,  1.0000,  3.0000])
    """
    return ROTATE_ANGLE_AXIS(omega, v)


def angle_axis_to_rotation_matrix(omega: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``R = exp([omega]_x)`` of angle-axis vectors (Rodrigues).

    Args:
        omega: angle-axis vectors (radians), shape ``(*, 3)``.

    Returns:
        Rotation matrices, shape ``(*, 3, 3)``.

    Jacobian:
        ``torch_imgeom.jacobians.angle_axis_to_rotation_matrix(omega)`` returns ``(R, J)``
        with ``J`` of shape ``(*, 9, 3)``: the rows of ``R`` flattened row by row
        (``r = vec(R^T)``) against ``omega``.

    Example:
        >>> import torch, torch_imgeom
        >>> torch_imgeom.angle_axis_to_rotation_matrix(torch.zeros(3))
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    return ANGLE_AXIS_TO_ROTATION_MATRIX(omega)
