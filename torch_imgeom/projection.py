"""Sections 3, 7 and 8 of the seed: projective maps followed by dehomogenization.

``project_points`` (3x4 camera) and ``apply_homography`` (3x3) are the same math,
x~ = dehom(M x), so they share one implementation here. ``project_points_normalized``
chains the rotation of section 6 with the same dehomogenization.

Dehomogenization divides exactly: a point with w = 0 maps to inf/nan by IEEE rules.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from . import _dispatch
from ._function import jvp_from_jacobians
from ._linalg import matvec, outer, rmatvec
from ._registry import Op, register
from .rotation import rotate_jacobians, rotate_value, rotate_vjp


def dehomogenize(h: torch.Tensor) -> torch.Tensor:
    """(x, y, w) -> (x / w, y / w), shape ``(*, 2)``."""
    return h[..., :2] / h[..., 2:]


def dehomogenize_jacobian(h: torch.Tensor) -> torch.Tensor:
    """d(x/w, y/w)/d(x, y, w) = [[1/w, 0, -x~/w], [0, 1/w, -y~/w]], shape ``(*, 2, 3)``."""
    inv_w = 1.0 / h[..., 2:]
    p = h[..., :2] * inv_w
    eye = torch.eye(2, dtype=h.dtype, device=h.device)
    return torch.cat([eye * inv_w.unsqueeze(-1), (-p * inv_w).unsqueeze(-1)], dim=-1)


def dehomogenize_vjp(grad: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """D^T g = (g / w, -(g . x~) / w) without forming D, shape ``(*, 3)``."""
    inv_w = 1.0 / h[..., 2:]
    p = h[..., :2] * inv_w
    scaled = grad * inv_w
    return torch.cat([scaled, -(scaled * p).sum(dim=-1, keepdim=True)], dim=-1)


# --- x~ = dehom(M x), M (*, 3, k), x (*, k) -------------------------------------------


def _projective_value(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return dehomogenize(matvec(M, x))


def _projective_jacobians(M: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    h = matvec(M, x)
    dehom = dehomogenize_jacobian(h)
    k = x.shape[-1]
    # dx~/dm = D (x) x^T with m = vec(M^T) (eqs. 8 and 26).
    jac_m = (dehom.unsqueeze(-1) * x.unsqueeze(-2).unsqueeze(-2)).flatten(-2)
    jac_x = dehom @ M  # eqs. 9 and 27
    batch = h.shape[:-1]
    return dehomogenize(h), jac_m.expand(*batch, 2, 3 * k), jac_x.expand(*batch, 2, k)


def _projective_vjp(
    grad: torch.Tensor, needs: tuple[bool, ...], M: torch.Tensor, x: torch.Tensor
) -> tuple[torch.Tensor | None, ...]:
    q = dehomogenize_vjp(grad, matvec(M, x))
    return (outer(q, x) if needs[0] else None, rmatvec(M, q) if needs[1] else None)


def _projective_jvp(tangents: tuple[torch.Tensor | None, ...], M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    tM, tx = tangents
    h = matvec(M, x)
    th = None
    if tM is not None:
        th = matvec(tM, x)
    if tx is not None:
        th = matvec(M, tx) if th is None else th + matvec(M, tx)
    return matvec(dehomogenize_jacobian(h), th)


register(
    Op(
        name="project_points",
        args=(("P", (3, 4)), ("X", (4,))),
        value=_projective_value,
        vjp=_projective_vjp,
        jvp=_projective_jvp,
        jacobians=_projective_jacobians,
    )
)
register(
    Op(
        name="apply_homography",
        args=(("H", (3, 3)), ("x", (3,))),
        value=_projective_value,
        vjp=_projective_vjp,
        jvp=_projective_jvp,
        jacobians=_projective_jacobians,
    )
)


# --- x~ = dehom(R(omega) X + t) ------------------------------------------------------


def _normalized_value(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    return dehomogenize(rotate_value(omega, X) + t)


def _normalized_jacobians(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, ...]:
    rotated, jac_rot_omega, rot = rotate_jacobians(omega, X)
    h = rotated + t
    dehom = dehomogenize_jacobian(h)  # eq. 24 is this matrix
    batch = h.shape[:-1]
    return dehomogenize(h), dehom @ jac_rot_omega, dehom, (dehom @ rot).expand(*batch, 2, 3)


def _normalized_vjp(
    grad: torch.Tensor, needs: tuple[bool, ...], omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor
) -> Sequence[torch.Tensor | None]:
    q = dehomogenize_vjp(grad, rotate_value(omega, X) + t)
    grad_omega, grad_X = rotate_vjp(q, (needs[0], needs[2]), omega, X)
    return grad_omega, q, grad_X


def _normalized_jvp(
    tangents: tuple[torch.Tensor | None, ...], omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor
) -> torch.Tensor:
    _, *jacs = _normalized_jacobians(omega, t, X)
    return jvp_from_jacobians(jacs, tangents, [1, 1, 1])


register(
    Op(
        name="project_points_normalized",
        args=(("omega", (3,)), ("t", (3,)), ("X", (3,))),
        value=_normalized_value,
        vjp=_normalized_vjp,
        jvp=_normalized_jvp,
        jacobians=_normalized_jacobians,
    )
)


def project_points(P: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Project homogeneous 3D points by 3x4 cameras and dehomogenize (seed section 3).

    ``x = P X`` (eq. 7), then ``x~ = (x / w, y / w)``. The division is exact: ``w = 0``
    gives inf/nan by IEEE rules, with no ``eps`` bias.

    Args:
        P: camera matrices, shape ``(*, 3, 4)``.
        X: homogeneous points ``(X, Y, Z, T)``, shape ``(*, 4)``.

    Returns:
        Image points, shape ``(*, 2)`` over the broadcast batch shape.

    Jacobian:
        ``torch_imgeom.jacobians.project_points(P, X)`` returns ``(x~, J_P, J_X)``:
        ``J_P`` of shape ``(*, 2, 12)`` against ``p = vec(P^T)`` (P row by row, eq. 8) and
        ``J_X`` of shape ``(*, 2, 4)`` (eq. 9).

    Example:
        >>> import torch, torch_imgeom
        >>> P = torch.eye(3, 4)
        >>> torch_imgeom.project_points(P, torch.tensor([2.0, 4.0, 2.0, 1.0]))
        tensor([1., 2.])
    """
    return _dispatch.apply("project_points", P, X)


def apply_homography(H: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Map homogeneous 2D points by homographies and dehomogenize (seed section 8).

    ``x' = H x`` (eq. 25), then ``x~' = (x' / w', y' / w')``; exact division as in
    ``project_points``.

    Args:
        H: homographies, shape ``(*, 3, 3)``.
        x: homogeneous points ``(x, y, w)``, shape ``(*, 3)``.

    Returns:
        Mapped inhomogeneous points, shape ``(*, 2)`` over the broadcast batch shape.

    Jacobian:
        ``torch_imgeom.jacobians.apply_homography(H, x)`` returns ``(x~', J_H, J_x)``:
        ``J_H`` of shape ``(*, 2, 9)`` against ``h = vec(H^T)`` (eq. 26) and ``J_x`` of
        shape ``(*, 2, 3)`` (eq. 27).

    Example:
        >>> import torch, torch_imgeom
        >>> H = torch.tensor([[2.0, 0.0, 1.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]])
        >>> torch_imgeom.apply_homography(H, torch.tensor([1.0, 1.0, 1.0]))
        tensor([3., 2.])
    """
    return _dispatch.apply("apply_homography", H, x)


def project_points_normalized(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Project 3D points by normalized cameras ``[R(omega) | t]`` (seed section 7).

    ``x^ = R(omega) X + t`` (eq. 20), then ``(x^ / w^, y^ / w^)``: normalized image
    coordinates (no intrinsics), exact division.

    Args:
        omega: camera rotations as angle-axis vectors (radians), shape ``(*, 3)``.
        t: camera translations, shape ``(*, 3)``.
        X: inhomogeneous 3D points, shape ``(*, 3)``.

    Returns:
        Normalized image points, shape ``(*, 2)`` over the broadcast batch shape.

    Jacobian:
        ``torch_imgeom.jacobians.project_points_normalized(omega, t, X)`` returns
        ``(x, J_omega, J_t, J_X)``, each ``(*, 2, 3)`` (eqs. 22-24).

    Example:
        >>> import torch, torch_imgeom
        >>> omega, t = torch.zeros(3), torch.tensor([0.0, 0.0, 1.0])
        >>> torch_imgeom.project_points_normalized(omega, t, torch.tensor([1.0, 2.0, 1.0]))
        tensor([0.5000, 1.0000])
    """
    return _dispatch.apply("project_points_normalized", omega, t, X)
