"""Explicit batched Jacobians, for Gauss-Newton and Levenberg-Marquardt users.

Each function has the name of the op in ``torch_imgeom`` and returns
``(value, J_1, ..., J_k)``: one Jacobian per tensor input, in argument order, each of
shape ``(*, out_dim, in_dim)`` over the broadcast batch shape. Matrix inputs are
flattened row by row (``p = vec(P^T)``), as in the seed. ``sinc`` is elementwise and
returns its derivative with ``x``'s shape; ``vector_norm`` gives ``(*, 1, n)``.

The Jacobians are the analytic formulas, not autograd; they carry no autograd graph of
their own beyond plain torch ops.
"""

from __future__ import annotations

import torch

from . import _dispatch


def sinc(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sinc and its derivative ``cos(x)/x - sin(x)/x^2`` (seed eq. 2).

    Args:
        x: radians, shape ``(*)``.

    Returns:
        ``(sinc(x), dsinc/dx)``, both of shape ``(*)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> jacobians.sinc(torch.tensor([1.0]))
        (tensor([0.8415]), tensor([-0.3012]))
    """
    return _dispatch.jacobians("sinc", x)


def parameterize_homogeneous(v_bar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Parameters of homogeneous vectors and the Jacobian of eq. 3.

    Args:
        v_bar: nonzero homogeneous vectors, shape ``(*, n)``, ``n >= 2``.

    Returns:
        ``(v, J)``: ``v`` of shape ``(*, n-1)``, ``J = dv/dv_bar`` of shape ``(*, n-1, n)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> v, J = jacobians.parameterize_homogeneous(torch.tensor([1.0, 0.0, 0.0]))
        >>> J[:, 1:]  # 2 I / a at b = 0
        tensor([[2., 0.],
                [0., 2.]])
    """
    return _dispatch.jacobians("parameterize_homogeneous", v_bar)


def deparameterize_homogeneous(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit vectors from parameters and the Jacobian of eq. 5 (eq. 6, corrected).

    Args:
        v: parameters, shape ``(*, n-1)``.

    Returns:
        ``(v_bar, J)``: ``v_bar`` of shape ``(*, n)``, ``J = dv_bar/dv`` of shape
        ``(*, n, n-1)``; first row ``da/dv``, then ``db/dv``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> v_bar, J = jacobians.deparameterize_homogeneous(torch.tensor([1.0, 0.0]))
        >>> J.shape
        torch.Size([3, 2])
        >>> J[0]  # da/dv = -b^T / 2
        tensor([-0.2397, -0.0000])
    """
    return _dispatch.jacobians("deparameterize_homogeneous", v)


def normalize_homogeneous_parameter(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The wrap of eq. 4 and its Jacobian.

    Args:
        v: parameters, shape ``(*, m)``.

    Returns:
        ``(v', J)``: ``v'`` of shape ``(*, m)``, ``J = dv'/dv`` of shape ``(*, m, m)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> jacobians.normalize_homogeneous_parameter(torch.tensor([1.0, 0.0]))[1]
        tensor([[1., 0.],
                [0., 1.]])
    """
    return _dispatch.jacobians("normalize_homogeneous_parameter", v)


def project_points(P: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Projection ``dehom(P X)`` and its Jacobians (eqs. 8 and 9).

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
    """
    return _dispatch.jacobians("project_points", P, X)


def affine_transform(
    A: torch.Tensor, t: torch.Tensor, v: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Affine map ``A v + t`` and its Jacobians (eqs. 11-13).

    Args:
        A: shape ``(*, m, n)``.
        t: shape ``(*, m)``.
        v: shape ``(*, n)``.

    Returns:
        ``(v', J_A, J_t, J_v)``: ``J_A = I (x) v^T`` of shape ``(*, m, m*n)`` against ``A``
        row by row, ``J_t = I`` of shape ``(*, m, m)``, ``J_v = A`` of shape ``(*, m, n)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> _, J_A, _, _ = jacobians.affine_transform(torch.eye(2), torch.zeros(2), torch.tensor([1.0, 2.0]))
        >>> J_A
        tensor([[1., 2., 0., 0.],
                [0., 0., 1., 2.]])
    """
    return _dispatch.jacobians("affine_transform", A, t, v)


def vector_norm(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Norm and its Jacobian ``v^T / ||v||`` (eq. 14; zero at ``v = 0``).

    Args:
        v: shape ``(*, n)``.

    Returns:
        ``(||v||, J)``: norms of shape ``(*)``, ``J`` of shape ``(*, 1, n)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> jacobians.vector_norm(torch.tensor([3.0, 4.0]))
        (tensor(5.), tensor([[0.6000, 0.8000]]))
    """
    return _dispatch.jacobians("vector_norm", v)


def rotate_angle_axis(omega: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotation ``exp([omega]_x) v`` and its Jacobians (eqs. 17 and 18).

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
    """
    return _dispatch.jacobians("rotate_angle_axis", omega, v)


def angle_axis_to_rotation_matrix(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation matrix and its Jacobian.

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
    """
    return _dispatch.jacobians("angle_axis_to_rotation_matrix", omega)


def project_points_normalized(
    omega: torch.Tensor, t: torch.Tensor, X: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Projection by ``[R(omega) | t]`` and its Jacobians (eqs. 22-24).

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
    """
    return _dispatch.jacobians("project_points_normalized", omega, t, X)


def apply_homography(H: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Homography transfer ``dehom(H x)`` and its Jacobians (eqs. 26 and 27).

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
    """
    return _dispatch.jacobians("apply_homography", H, x)
