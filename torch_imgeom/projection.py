"""Sections 3, 7 and 8 of the seed: projective maps followed by dehomogenization.

``project_points`` (3x4 camera) and ``apply_homography`` (3x3) are the same math,
x~ = dehom(M x), so they share one implementation here. ``project_points_normalized``
chains the rotation of section 6 with the same dehomogenization.

Dehomogenization divides exactly: a point with w = 0 maps to inf/nan by IEEE rules.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from . import _reference
from ._checks import Arg
from ._linalg import cross, matvec, outer, rmatvec
from ._op import Edge, Op
from .rotation import edge_axis_angles, rotate_value, rotate_vjp, rotation_and_left_jacobian


def dehomogenize(h: torch.Tensor) -> torch.Tensor:
    """(x, y, w) -> (x / w, y / w), shape ``(*, 2)``."""
    return h[..., :2] / h[..., 2:]


def dehomogenize_jacobian(h: torch.Tensor) -> torch.Tensor:
    """D = d(x/w, y/w)/d(x, y, w) = [[1/w, 0, -x~/w], [0, 1/w, -y~/w]], shape ``(*, 2, 3)``.

    The two zeros are structural: written, so they stay 0 at w = 0.
    """
    # Slices, not h[..., 2]: a 0-dim intermediate times a Python float comes out float64 under
    # nested forward AD (jacfwd(jacfwd(f)) of a single point), a PyTorch type-promotion slip.
    inv_w = torch.reciprocal(h[..., 2:])
    p = h[..., :2] * inv_w
    zero = torch.zeros_like(inv_w)
    rows = [torch.cat([inv_w, zero, -p[..., :1] * inv_w], -1), torch.cat([zero, inv_w, -p[..., 1:] * inv_w], -1)]
    return torch.stack(rows, -2)


def dehomogenize_vjp(grad: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """D^T g = (g / w, -(g . x~) / w) without forming D, shape ``(*, 3)``."""
    inv_w = 1.0 / h[..., 2:]
    p = h[..., :2] * inv_w
    scaled = grad * inv_w
    return torch.cat([scaled, -(scaled * p).sum(dim=-1, keepdim=True)], dim=-1)


# --- x~ = dehom(M x), M (*, 3, k), x (*, k) -------------------------------------------


def projective_value(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """dehom(M x)."""
    return dehomogenize(matvec(M, x))


def _projective_jacobians(M: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    h = matvec(M, x)
    dehom = dehomogenize_jacobian(h)
    batch = h.shape[:-1]
    xb = x.expand(*batch, x.shape[-1])
    zeros = torch.zeros_like(xb)
    # dx~/dm = D (x) x^T with m = vec(M^T) (eqs. 8 and 26); D's zeros give structural zero blocks.
    inv_w = dehom[..., 0, 0:1]
    jac_m = torch.stack(
        [
            torch.cat([inv_w * xb, zeros, dehom[..., 0, 2:3] * xb], dim=-1),
            torch.cat([zeros, inv_w * xb, dehom[..., 1, 2:3] * xb], dim=-1),
        ],
        dim=-2,
    )
    return dehomogenize(h), jac_m, dehom @ M  # eqs. 9 and 27: J_x = D M


def _projective_vjp(
    grad: torch.Tensor, needs: Sequence[bool], M: torch.Tensor, x: torch.Tensor
) -> tuple[torch.Tensor | None, ...]:
    q = dehomogenize_vjp(grad, matvec(M, x))
    return (outer(q, x) if needs[0] else None, rmatvec(M, q) if needs[1] else None)


def _projective_jvp(tangents: Sequence[torch.Tensor | None], M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    tM, tx = tangents
    th = None
    if tM is not None:
        th = matvec(tM, x)
    if tx is not None:
        th = matvec(M, tx) if th is None else th + matvec(M, tx)
    if th is None:
        raise RuntimeError("jvp called without any tangent")
    return matvec(dehomogenize_jacobian(matvec(M, x)), th)


def _reference_projective(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return _reference.dehomogenize(_reference.matvec(M, x))


def _normal(gen: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(shape, generator=gen, dtype=torch.float64)


def _uniform(gen: torch.Generator, shape: Sequence[int], lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(tuple(shape), generator=gen, dtype=torch.float64)


def _sample_project_points(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    P = torch.eye(3, 4, dtype=torch.float64) + 0.1 * _normal(gen, *b[0], 3, 4)
    X = torch.cat(
        [_normal(gen, *b[1], 2), _uniform(gen, (*b[1], 1), 2.5, 4.0), _uniform(gen, (*b[1], 1), 0.8, 1.2)], dim=-1
    )
    return P, X


def _sample_apply_homography(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    H = torch.eye(3, dtype=torch.float64) + 0.05 * _normal(gen, *b[0], 3, 3)
    x = torch.cat([_uniform(gen, (*b[1], 2), -1.0, 1.0), _uniform(gen, (*b[1], 1), 0.8, 1.2)], dim=-1)
    return H, x


def _edges_projective(k: int, seed: int) -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(seed)
    M = _normal(gen, 5, 3, k)
    x = _normal(gen, 5, k)
    x[:, 2] = x[:, 2].abs() + 2.0
    M[:, 2] = torch.nn.functional.one_hot(torch.tensor(2), k).double()  # w = x_2 exactly
    tiny_w, small_w = x.clone(), x.clone()
    tiny_w[:, 2] = torch.tensor([1e-3, -1e-3, 2e-3, 3e-3, -5e-3], dtype=torch.float64)
    small_w[:, 2] = 10 * tiny_w[:, 2]
    f32 = lambda t: t.float().double()  # noqa: E731
    return (
        Edge("random", (f32(_normal(gen, 5, 3, k)), f32(_normal(gen, 5, k)))),
        # gradgradcheck's finite differences of the 1/w^3 terms are too coarse at w = 1e-3; the
        # exact second-order comparisons still cover it.
        Edge("w ~ 1e-3", (f32(M), f32(tiny_w)), second_order=False, fd_step=1e-8),
        Edge("w ~ 1e-2", (f32(M), f32(small_w))),
    )


def _kornia_projective(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    import kornia.geometry as kg

    return kg.conversions.convert_points_from_homogeneous(_reference.matvec(M, x), eps=0.0)


PROJECT_POINTS = Op(
    name="project_points",
    args=(Arg("P", (3, 4)), Arg("X", (4,))),
    out=(2,),
    value=projective_value,
    vjp=_projective_vjp,
    jvp=_projective_jvp,
    jacobians=_projective_jacobians,
    reference=_reference_projective,
    sample=_sample_project_points,
    edges=_edges_projective(4, 30),
    kornia=_kornia_projective,
    cpp=True,
    jacobians_doc="""Projection ``dehom(P X)`` and its Jacobians (eqs. 8 and 9).

    Args:
        P: cameras, shape ``(*, 3, 4)``.
        X: homogeneous points, shape ``(*, 4)``.

    Returns:
        ``(x, J_P, J_X)``: ``x`` of shape ``(*, 2)``, ``J_P`` of shape ``(*, 2, 12)`` against
        ``P`` row by row, ``J_X`` of shape ``(*, 2, 4)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> x, J_P, J_X = jacobians.project_points(torch.eye(3, 4), torch.tensor([1.0, 2.0, 2.0, 1.0]))
        >>> J_P.shape
        torch.Size([2, 12])
        >>> J_X
        tensor([[ 0.5000,  0.0000, -0.2500,  0.0000],
                [ 0.0000,  0.5000, -0.5000,  0.0000]])
    """,
)

APPLY_HOMOGRAPHY = Op(
    name="apply_homography",
    args=(Arg("H", (3, 3)), Arg("x", (3,))),
    out=(2,),
    value=projective_value,
    vjp=_projective_vjp,
    jvp=_projective_jvp,
    jacobians=_projective_jacobians,
    reference=_reference_projective,
    sample=_sample_apply_homography,
    edges=_edges_projective(3, 80),
    kornia=_kornia_projective,
    cpp=True,
    jacobians_doc="""Homography transfer ``dehom(H x)`` and its Jacobians (eqs. 26 and 27).

    Args:
        H: homographies, shape ``(*, 3, 3)``.
        x: homogeneous points, shape ``(*, 3)``.

    Returns:
        ``(x', J_H, J_x)``: ``x'`` of shape ``(*, 2)``, ``J_H`` of shape ``(*, 2, 9)`` against
        ``H`` row by row, ``J_x`` of shape ``(*, 2, 3)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> _, J_H, _ = jacobians.apply_homography(torch.eye(3), torch.tensor([2.0, 3.0, 1.0]))
        >>> J_H
        tensor([[ 2.,  3.,  1.,  0.,  0.,  0., -4., -6., -2.],
                [ 0.,  0.,  0.,  2.,  3.,  1., -6., -9., -3.]])
    """,
)


# --- x~ = dehom(R(omega) X + t) ------------------------------------------------------


def normalized_value(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """dehom(R(omega) X + t)."""
    return dehomogenize(rotate_value(omega, X) + t)


def _normalized_jacobians(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, ...]:
    # J_omega = D d(R X)/domega = -D [R X]_x J_l (rotation_and_left_jacobian): the C++ kernels'
    # formula too, so that both backends agree also where an input is inf.
    rot, left = rotation_and_left_jacobian(omega)
    rotated = matvec(rot, X)
    h = rotated + t
    dehom = dehomogenize_jacobian(h)  # eq. 24 is this matrix
    # rows (R X) x D_r: cross products, not D @ [R X]_x, whose structural zeros times an inf
    # entry of D would be nan where the C++ kernel has inf
    rows = cross(rotated.unsqueeze(-2).expand_as(dehom), dehom)
    return dehomogenize(h), rows @ left, dehom, dehom @ rot


def _normalized_vjp(
    grad: torch.Tensor, needs: Sequence[bool], omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor
) -> Sequence[torch.Tensor | None]:
    q = dehomogenize_vjp(grad, rotate_value(omega, X) + t)
    grad_omega, grad_X = rotate_vjp(q, (needs[0], needs[2]), omega, X)
    return grad_omega, q, grad_X


def _reference_normalized(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    return _reference.dehomogenize(_reference.matvec(_reference.rotation_matrix(omega), X) + t)


def _sample_normalized(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    omega = 0.7 * _normal(gen, *b[0], 3)
    t = torch.cat([0.1 * _normal(gen, *b[1], 2), _uniform(gen, (*b[1], 1), 3.5, 4.5)], dim=-1)
    X = _uniform(gen, (*b[2], 3), -1.0, 1.0)
    return omega, t, X


def _edges_normalized() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(70)
    omega = edge_axis_angles(71)
    n = omega.shape[0]
    t = (torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64) + 0.1 * _normal(gen, n, 3)).float().double()
    X = _normal(gen, n, 3).float().double()
    return (
        Edge("angles 0..1e3", (omega, t, X)),
        Edge("random", ((0.5 * _normal(gen, 5, 3)).float().double(), t[:5], _normal(gen, 5, 3).float().double())),
    )


def _kornia_normalized(omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    import kornia.geometry as kg

    batch = torch.broadcast_shapes(omega.shape[:-1], t.shape[:-1], X.shape[:-1])
    pose = torch.eye(4, dtype=X.dtype).repeat(*batch, 1, 1)
    pose[..., :3, :3] = kg.conversions.axis_angle_to_rotation_matrix(omega.expand(*batch, 3).reshape(-1, 3)).reshape(
        *batch, 3, 3
    )
    pose[..., :3, 3] = t.expand(*batch, 3)
    cam = kg.linalg.transform_points(pose.reshape(-1, 4, 4), X.expand(*batch, 3).reshape(-1, 1, 3)).reshape(*batch, 3)
    return kg.conversions.convert_points_from_homogeneous(cam, eps=0.0)


PROJECT_POINTS_NORMALIZED = Op(
    name="project_points_normalized",
    args=(Arg("omega", (3,)), Arg("t", (3,)), Arg("X", (3,))),
    out=(2,),
    value=normalized_value,
    vjp=_normalized_vjp,
    jacobians=_normalized_jacobians,
    reference=_reference_normalized,
    sample=_sample_normalized,
    edges=_edges_normalized(),
    kornia=_kornia_normalized,
    cpp=True,
    jacobians_doc="""Projection by ``[R(omega) | t]`` and its Jacobians (eqs. 22-24).

    Args:
        omega: angle-axis rotations (radians), shape ``(*, 3)``.
        t: translations, shape ``(*, 3)``.
        X: inhomogeneous points, shape ``(*, 3)``.

    Returns:
        ``(x, J_omega, J_t, J_X)``: ``x`` of shape ``(*, 2)``, each Jacobian ``(*, 2, 3)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> x, J_omega, J_t, J_X = jacobians.project_points_normalized(
        ...     torch.zeros(3), torch.zeros(3), torch.tensor([0.0, 0.0, 2.0]))
        >>> J_t
        tensor([[0.5000, 0.0000, -0.0000],
                [0.0000, 0.5000, -0.0000]])
    """,
)


# --- the BAL (Snavely / Bundler) camera: dehom, radial distortion, focal length ----------
#
# camera = (w, t, f, k1, k2): P = R(w) X + t, p = -P[:2] / P[2] (the camera looks down -z),
# r2 = |p|^2, d = 1 + k1 r2 + k2 r2^2, predicted = f d p. With x_n = dehom(R X + t) (section 7,
# p = -x_n) and the distortion Jacobian Jp = d(f d p)/dp = f (d I + 2 (k1 + 2 k2 r2) p p^T):
#   d/d(w, t, X) = -Jp J_(w, t, X)(x_n),  d/df = d p,  d/dk1 = f r2 p,  d/dk2 = f r2^2 p.


def _bal_distortion(p: torch.Tensor, camera: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(predicted, d, r2, Jp) of p (*, 2) for the intrinsics f, k1, k2 of camera (*, 9)."""
    f, k1, k2 = camera[..., 6:7], camera[..., 7:8], camera[..., 8:9]
    r2 = (p * p).sum(-1, keepdim=True)
    d = 1.0 + r2 * (k1 + k2 * r2)
    eye = torch.eye(2, dtype=p.dtype, device=p.device)
    slope = 2.0 * (k1 + 2.0 * k2 * r2)
    jp = f.unsqueeze(-1) * (d.unsqueeze(-1) * eye + slope.unsqueeze(-1) * outer(p, p))
    return f * d * p, d, r2, jp


def bal_value(camera: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """f d(p) p with p = -dehom(R(w) X + t)."""
    p = -normalized_value(camera[..., 0:3], camera[..., 3:6], X)
    return _bal_distortion(p, camera)[0]


def _bal_jacobians(camera: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x_n, j_w, j_t, j_x = _normalized_jacobians(camera[..., 0:3], camera[..., 3:6], X)
    p = -x_n
    predicted, d, r2, jp = _bal_distortion(p, camera)
    f = camera[..., 6:7]
    j_pose = -(jp @ torch.cat([j_w, j_t], dim=-1))
    j_intrinsics = torch.stack([d * p, f * r2 * p, f * r2 * r2 * p], dim=-1)
    return predicted, torch.cat([j_pose, j_intrinsics], dim=-1), -(jp @ j_x)


def _bal_vjp(
    grad: torch.Tensor, needs: Sequence[bool], camera: torch.Tensor, X: torch.Tensor
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    omega, t = camera[..., 0:3], camera[..., 3:6]
    h = rotate_value(omega, X) + t
    p = -dehomogenize(h)
    _, d, r2, jp = _bal_distortion(p, camera)
    f = camera[..., 6:7]
    q = -(grad.unsqueeze(-2) @ jp).squeeze(-2)  # (dpred/dx_n)^T g, x_n = -p; Jp is symmetric
    q_h = dehomogenize_vjp(q, h)
    grad_omega, grad_X = rotate_vjp(q_h, (needs[0], needs[1]), omega, X)
    grad_camera = None
    if needs[0]:
        g_dot_p = (grad * p).sum(-1, keepdim=True)
        grad_camera = torch.cat([grad_omega, q_h, d * g_dot_p, f * r2 * g_dot_p, f * r2 * r2 * g_dot_p], dim=-1)  # type: ignore[list-item]
    return grad_camera, grad_X


def _reference_bal(camera: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    P = _reference.matvec(_reference.rotation_matrix(camera[..., 0:3]), X) + camera[..., 3:6]
    p = -P[..., :2] / P[..., 2:]
    r2 = (p * p).sum(-1, keepdim=True)
    return camera[..., 6:7] * (1.0 + camera[..., 7:8] * r2 + camera[..., 8:9] * r2 * r2) * p


def _sample_bal(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    """BAL-like cameras (small rotations, points in front: P.z < 0) and points."""
    w = 0.3 * _normal(gen, *b[0], 3)
    t = torch.cat([0.2 * _normal(gen, *b[0], 2), _uniform(gen, (*b[0], 1), -5.0, -4.0)], dim=-1)
    f = _uniform(gen, (*b[0], 1), 400.0, 600.0)
    k = torch.cat([0.1 * _normal(gen, *b[0], 1), 0.01 * _normal(gen, *b[0], 1)], dim=-1)
    X = _uniform(gen, (*b[1], 3), -1.0, 1.0)
    return torch.cat([w, t, f, k], dim=-1), X


def _edges_bal() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(90)
    omega = edge_axis_angles(91)
    n = omega.shape[0]
    camera, X = _sample_bal(gen, [(n,), (n,)])
    camera[:, 0:3] = omega
    camera[:, 3:6] = torch.tensor([0.0, 0.0, -4.0], dtype=torch.float64) + 0.1 * _normal(gen, n, 3)
    return (Edge("angles 0..1e3", (camera.float().double(), X.float().double())),)


PROJECT_POINTS_BAL = Op(
    name="project_points_bal",
    args=(Arg("camera", (9,)), Arg("X", (3,))),
    out=(2,),
    value=bal_value,
    vjp=_bal_vjp,
    jacobians=_bal_jacobians,
    reference=_reference_bal,
    sample=_sample_bal,
    edges=_edges_bal(),
    cpp=True,
    # Pixels: f ~ 500 times normalized coordinates, so entries carry f's rounding. Measured worst
    # on the samples: 22 eps32 and 196 eps64 in units of (1 + |ref|).
    k32=32.0,
    k64=256.0,
    jacobians_doc="""BAL camera projection and its Jacobians (section 7 chained with distortion).

    Args:
        camera: BAL cameras ``(w (3), t (3), f, k1, k2)``, shape ``(*, 9)``.
        X: world points, shape ``(*, 3)``.

    Returns:
        ``(x, J_camera, J_X)``: ``x`` of shape ``(*, 2)`` (pixels), ``J_camera`` of shape
        ``(*, 2, 9)`` in the camera's parameter order, ``J_X`` of shape ``(*, 2, 3)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> camera = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0])
        >>> x, J_camera, J_X = jacobians.project_points_bal(camera, torch.tensor([0.0, 0.0, -4.0]))
        >>> J_camera[:, 3:6] + 0.0  # -f / P.z along x and y (+ 0.0 turns -0. into 0.)
        tensor([[25.,  0.,  0.],
                [ 0., 25.,  0.]])
    """,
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
    return PROJECT_POINTS(P, X)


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
    return APPLY_HOMOGRAPHY(H, x)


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
    return PROJECT_POINTS_NORMALIZED(omega, t, X)


def project_points_bal(camera: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Project world points by BAL ("Bundle Adjustment in the Large") cameras, in pixels.

    The camera model of Bundler and of Ceres's BAL example: ``P = R(w) X + t``,
    ``p = -P[:2] / P[2]`` (the camera looks down its -z axis), ``r2 = |p|^2``,
    ``d = 1 + k1 r2 + k2 r2^2``, ``x = f d p``. Division by ``P[2]`` is exact (IEEE at 0).

    Args:
        camera: cameras ``(w (3, angle-axis, radians), t (3), f, k1, k2)``, shape ``(*, 9)``.
        X: world points, shape ``(*, 3)``.

    Returns:
        Image points, shape ``(*, 2)`` over the broadcast batch shape.

    Jacobian:
        ``torch_imgeom.jacobians.project_points_bal(camera, X)`` returns ``(x, J_camera, J_X)``,
        ``J_camera`` of shape ``(*, 2, 9)`` and ``J_X`` of shape ``(*, 2, 3)``.

    Example:
        >>> import torch, torch_imgeom
        >>> camera = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0])
        >>> torch_imgeom.project_points_bal(camera, torch.tensor([1.0, 2.0, -4.0]))
        tensor([25., 50.])
    """
    return PROJECT_POINTS_BAL(camera, X)
