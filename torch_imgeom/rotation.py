"""Section 6 of the seed: rotation by an angle-axis vector (Rodrigues' formula).

With theta = ||omega|| and the cancellation-free coefficients

    A = sinc(theta),            B = (1 - cos theta) / theta^2,
    C = A'(theta) / theta,      D = B'(theta) / theta,

R(omega) = I + A [omega]_x + B [omega]_x^2 holds for every angle (no small-angle branch:
the series live inside A..D), and eq. 17 becomes, with u = omega x v, w = omega x u,

    dv'/domega = A [-v]_x + u (C omega)^T + w (D omega)^T + B ([omega]_x [-v]_x + [-u]_x).
"""

from __future__ import annotations

import torch

from . import _dispatch
from ._function import jvp_from_jacobians
from ._linalg import cross, dot, outer, skew, vee_antisymmetric
from ._registry import Op, register
from ._series import one_minus_cos_deriv_over_x, one_minus_cos_over_sq, sinc_deriv_over_x, sinc_sq_arg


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
    jac_v = rotation_matrix_value(omega).expand(*value.shape[:-1], 3, 3)
    return value, jac_omega, jac_v


def rotate_vjp(
    grad: torch.Tensor, needs: tuple[bool, ...], omega: torch.Tensor, v: torch.Tensor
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


def _rotate_jvp(tangents: tuple[torch.Tensor | None, ...], omega: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    _, jac_omega, jac_v = rotate_jacobians(omega, v)
    return jvp_from_jacobians([jac_omega, jac_v], tangents, [1, 1])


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


def rotation_matrix_vjp(grad: torch.Tensor, needs: tuple[bool, ...], omega: torch.Tensor) -> tuple[torch.Tensor]:
    """sum_ij G_ij dR_ij/domega, using <G, [u]_x> = vee(G) . u."""
    a, b, c, d = rodrigues_coefficients(omega)
    k = skew(omega)
    k2 = k @ k
    g_k = (grad * k).sum(dim=(-2, -1)).unsqueeze(-1)
    g_k2 = (grad * k2).sum(dim=(-2, -1)).unsqueeze(-1)
    kt = k.transpose(-1, -2)
    sym = grad @ kt + kt @ grad
    return ((c * g_k + d * g_k2) * omega + a * vee_antisymmetric(grad) + b * vee_antisymmetric(sym),)


def _rotation_matrix_jvp(tangents: tuple[torch.Tensor | None, ...], omega: torch.Tensor) -> torch.Tensor:
    _, jac = rotation_matrix_jacobians(omega)
    flat = jvp_from_jacobians([jac], tangents, [1])
    # reshape, not unflatten: the legacy vmap of batched forward grads has no unflatten rule
    return flat.reshape(*flat.shape[:-1], 3, 3)


register(
    Op(
        name="rotate_angle_axis",
        args=(("omega", (3,)), ("v", (3,))),
        value=rotate_value,
        vjp=rotate_vjp,
        jvp=_rotate_jvp,
        jacobians=rotate_jacobians,
    )
)
register(
    Op(
        name="angle_axis_to_rotation_matrix",
        args=(("omega", (3,)),),
        value=rotation_matrix_value,
        vjp=rotation_matrix_vjp,
        jvp=_rotation_matrix_jvp,
        jacobians=rotation_matrix_jacobians,
        value_dims=2,
    )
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
    return _dispatch.apply("rotate_angle_axis", omega, v)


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
    return _dispatch.apply("angle_axis_to_rotation_matrix", omega)
