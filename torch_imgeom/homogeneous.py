"""Section 2 of the seed: minimal parameterization of a homogeneous n-vector.

A unit vector v_bar = (a, b) on S^(n-1) is written v = 2 phi b / ||b|| with
phi = atan2(||b||, a) (eq. 3, where phi = acos(a) for unit input, but atan2 stays
accurate as a -> 1 and takes any nonzero scale). Deparameterization (eq. 5) is

    v_bar = (cos(||v|| / 2), sinc(||v|| / 2) / 2 * v).

Homogeneous vectors are equal up to scale, so parameterization first flips the sign to
make a >= 0; the result then has ||v|| <= pi. After an update step ||v|| can exceed pi;
``normalize_homogeneous_parameter`` applies the wrap of eq. 4, which changes v_bar only
by sign.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from . import _dispatch
from ._function import jvp_from_jacobians
from ._linalg import dot, eye_like, outer
from ._registry import Op, register
from ._series import atan_sqrt_ratio, sinc_deriv_over_x, sinc_sq_arg, x_minus_sin_over_cube


def _min_size(minimum: int, what: str) -> object:
    def check(fn: str, inputs: Sequence[torch.Tensor]) -> None:
        x = inputs[0]
        if x.shape[-1] < minimum:
            raise ValueError(
                f"{fn}: argument '{what}' must have shape (*, n) with n >= {minimum}, got {tuple(x.shape)}"
            )

    return check


# --- parameterization ----------------------------------------------------------------


def _parameterization_parts(v_bar: torch.Tensor) -> dict[str, torch.Tensor]:
    """Sign-flipped (a, b) and the scalars of v = 2 g b, each ``(*, 1)`` but b."""
    sign = torch.where(v_bar[..., :1] < 0, -1.0, 1.0).to(v_bar.dtype)
    a = sign * v_bar[..., :1]
    b = sign * v_bar[..., 1:]
    a_sq = a * a
    b_sq = dot(b, b)
    # g = phi / ||b||. Where ||b|| <= a it is atan(sqrt(t)) / sqrt(t) / a with t = (||b||/a)^2,
    # smooth as b -> 0 (a -> 1 for unit input); elsewhere ||b|| >= ||v_bar|| / sqrt(2) > 0.
    near = b_sq <= a_sq
    one = torch.ones_like(a)
    a_safe = torch.where(near, a, one)
    ratio = torch.where(near, b_sq, torch.zeros_like(b_sq)) / (a_safe * a_safe)
    g_near = atan_sqrt_ratio(ratio)
    b_norm_far = torch.sqrt(torch.where(near, one, b_sq))
    phi_far = torch.atan2(b_norm_far, a)
    g = torch.where(near, g_near / a_safe, phi_far / b_norm_far)
    phi_sq = torch.where(near, ratio * g_near * g_near, phi_far * phi_far)
    return {"sign": sign, "a": a, "b": b, "g": g, "phi_sq": phi_sq, "rho_sq": a_sq + b_sq}


def _parameterize_value(v_bar: torch.Tensor) -> torch.Tensor:
    parts = _parameterization_parts(v_bar)
    return 2.0 * parts["g"] * parts["b"]


def _curvature_term(parts: dict[str, torch.Tensor]) -> torch.Tensor:
    """E / rho^3, E = (phi - sin phi cos phi) / sin^3 phi = 4 F(2 phi) / sinc(phi)^3."""
    phi_sq = parts["phi_sq"]
    sinc_phi = sinc_sq_arg(phi_sq)
    e = 4.0 * x_minus_sin_over_cube(4.0 * phi_sq) / (sinc_phi * sinc_phi * sinc_phi)
    rho_sq = parts["rho_sq"]
    return e / (rho_sq * torch.sqrt(rho_sq))


def _parameterize_jacobians(v_bar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    parts = _parameterization_parts(v_bar)
    sign, b, g = parts["sign"], parts["b"], parts["g"]
    m = b.shape[-1]
    # d v / d(a, b) = sign * [ -2 b / rho^2 | 2 g I - 2 (E / rho^3) b b^T ]
    jac_a = -2.0 * b / parts["rho_sq"]
    jac_b = 2.0 * g.unsqueeze(-1) * eye_like(b, m, b.shape[:-1]) - 2.0 * _curvature_term(parts).unsqueeze(-1) * outer(
        b, b
    )
    jac = sign.unsqueeze(-1) * torch.cat([jac_a.unsqueeze(-1), jac_b], dim=-1)
    return 2.0 * g * b, jac


def _parameterize_vjp(grad: torch.Tensor, needs: tuple[bool, ...], v_bar: torch.Tensor) -> tuple[torch.Tensor]:
    parts = _parameterization_parts(v_bar)
    sign, b = parts["sign"], parts["b"]
    b_dot_g = dot(b, grad)
    grad_a = -2.0 * b_dot_g / parts["rho_sq"]
    grad_b = 2.0 * parts["g"] * grad - 2.0 * _curvature_term(parts) * b_dot_g * b
    return (sign * torch.cat([grad_a, grad_b], dim=-1),)


def _parameterize_jvp(tangents: tuple[torch.Tensor | None, ...], v_bar: torch.Tensor) -> torch.Tensor:
    _, jac = _parameterize_jacobians(v_bar)
    return jvp_from_jacobians([jac], tangents, [1])


# --- deparameterization --------------------------------------------------------------


def _deparameterize_value(v: torch.Tensor) -> torch.Tensor:
    theta_sq = dot(v, v)
    a = torch.cos(0.5 * torch.sqrt(theta_sq))
    b = 0.5 * sinc_sq_arg(0.25 * theta_sq) * v
    return torch.cat([a, b], dim=-1)


def _deparameterize_jacobians(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    theta_sq = dot(v, v)
    half_sinc = sinc_sq_arg(0.25 * theta_sq)
    m = v.shape[-1]
    # da/dv = -b^T / 2 = -sinc(theta/2) v^T / 4 (eq. 6, row 1)
    jac_a = (-0.25 * half_sinc * v).unsqueeze(-2)
    # db/dv = sinc(theta/2) / 2 I + sinc'(theta/2) / (4 theta) v v^T; the seed prints sin for sinc.
    jac_b = (0.5 * half_sinc).unsqueeze(-1) * eye_like(v, m, v.shape[:-1]) + (
        0.125 * sinc_deriv_over_x(0.25 * theta_sq)
    ).unsqueeze(-1) * outer(v, v)
    return _deparameterize_value(v), torch.cat([jac_a, jac_b], dim=-2)


def _deparameterize_vjp(grad: torch.Tensor, needs: tuple[bool, ...], v: torch.Tensor) -> tuple[torch.Tensor]:
    theta_sq = dot(v, v)
    half_sinc = sinc_sq_arg(0.25 * theta_sq)
    grad_a, grad_b = grad[..., :1], grad[..., 1:]
    return (
        -0.25 * half_sinc * grad_a * v
        + 0.5 * half_sinc * grad_b
        + 0.125 * sinc_deriv_over_x(0.25 * theta_sq) * dot(v, grad_b) * v,
    )


def _deparameterize_jvp(tangents: tuple[torch.Tensor | None, ...], v: torch.Tensor) -> torch.Tensor:
    _, jac = _deparameterize_jacobians(v)
    return jvp_from_jacobians([jac], tangents, [1])


# --- the wrap of eq. 4 ---------------------------------------------------------------


def _wrap_scalars(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(f, c) with wrap(v) = f v and d wrap / dv = f I + c v v^T, each ``(*, 1)``."""
    theta = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    wraps = theta > math.pi
    safe = torch.where(wraps, theta, torch.ones_like(theta))
    turns = torch.ceil((safe - math.pi) / (2.0 * math.pi))
    factor = torch.where(wraps, 1.0 - 2.0 * math.pi * turns / safe, torch.ones_like(theta))
    slope = torch.where(wraps, 2.0 * math.pi * turns / (safe * safe * safe), torch.zeros_like(theta))
    return factor, slope


def _normalize_value(v: torch.Tensor) -> torch.Tensor:
    return _wrap_scalars(v)[0] * v


def _normalize_jacobians(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    factor, slope = _wrap_scalars(v)
    jac = factor.unsqueeze(-1) * eye_like(v, v.shape[-1], v.shape[:-1]) + slope.unsqueeze(-1) * outer(v, v)
    return factor * v, jac


def _normalize_vjp(grad: torch.Tensor, needs: tuple[bool, ...], v: torch.Tensor) -> tuple[torch.Tensor]:
    factor, slope = _wrap_scalars(v)
    return (factor * grad + slope * dot(v, grad) * v,)


def _normalize_jvp(tangents: tuple[torch.Tensor | None, ...], v: torch.Tensor) -> torch.Tensor:
    _, jac = _normalize_jacobians(v)
    return jvp_from_jacobians([jac], tangents, [1])


register(
    Op(
        name="parameterize_homogeneous",
        args=(("v_bar", (None,)),),
        value=_parameterize_value,
        vjp=_parameterize_vjp,
        jvp=_parameterize_jvp,
        jacobians=_parameterize_jacobians,
        extra_check=_min_size(2, "v_bar"),
    )
)
register(
    Op(
        name="deparameterize_homogeneous",
        args=(("v", (None,)),),
        shown={"v": ("n-1",)},
        value=_deparameterize_value,
        vjp=_deparameterize_vjp,
        jvp=_deparameterize_jvp,
        jacobians=_deparameterize_jacobians,
        extra_check=_min_size(1, "v"),
    )
)
register(
    Op(
        name="normalize_homogeneous_parameter",
        args=(("v", (None,)),),
        shown={"v": ("m",)},
        value=_normalize_value,
        vjp=_normalize_vjp,
        jvp=_normalize_jvp,
        jacobians=_normalize_jacobians,
        extra_check=_min_size(1, "v"),
    )
)


def parameterize_homogeneous(v_bar: torch.Tensor) -> torch.Tensor:
    """Minimal parameterization of homogeneous n-vectors (seed section 2, eq. 3).

    Any nonzero ``v_bar = (a, b)`` is accepted: it is taken up to scale and sign
    (flipped so that ``a >= 0``), and mapped to ``v = 2 atan2(||b||, a) b / ||b||``,
    which equals eq. 3 for unit input and has ``||v|| <= pi``. Accurate and smooth as
    ``a -> 1`` (``b -> 0``) and as ``a -> 0``. A zero vector gives nan.

    Args:
        v_bar: homogeneous vectors, shape ``(*, n)`` with ``n >= 2``.

    Returns:
        Parameter vectors, shape ``(*, n-1)``.

    Jacobian:
        ``torch_imgeom.jacobians.parameterize_homogeneous(v_bar)`` returns ``(v, J)`` with
        ``J`` of shape ``(*, n-1, n)`` against ``v_bar`` as given (not normalized): since
        ``v`` does not change with the scale of ``v_bar``, ``J v_bar = 0``.

    Example:
        >>> import torch, torch_imgeom
        >>> torch_imgeom.parameterize_homogeneous(torch.tensor([0.0, 0.0, 2.0]))
        tensor([0.0000, 3.1416])
    """
    return _dispatch.apply("parameterize_homogeneous", v_bar)


def deparameterize_homogeneous(v: torch.Tensor) -> torch.Tensor:
    """Unit homogeneous vectors from their minimal parameters (seed eq. 5).

    ``v_bar = (cos(||v||/2), sinc(||v||/2) / 2 * v)``, smooth for every ``v`` and of unit
    norm. ``a = cos(||v||/2)`` is nonnegative only for ``||v|| <= pi``: wrap with
    ``normalize_homogeneous_parameter`` after an update step if that matters.

    Args:
        v: parameter vectors, shape ``(*, n-1)`` with ``n-1 >= 1``.

    Returns:
        Unit vectors, shape ``(*, n)``.

    Jacobian:
        ``torch_imgeom.jacobians.deparameterize_homogeneous(v)`` returns ``(v_bar, J)`` with
        ``J`` of shape ``(*, n, n-1)`` (eq. 6, corrected: see ``docs/errata.md``).

    Example:
        >>> import torch, torch_imgeom
        >>> torch_imgeom.deparameterize_homogeneous(torch.tensor([0.0, torch.pi]))
        tensor([-4.3711e-08,  0.0000e+00,  1.0000e+00])
    """
    return _dispatch.apply("deparameterize_homogeneous", v)


def normalize_homogeneous_parameter(v: torch.Tensor) -> torch.Tensor:
    """Wrap parameter vectors back to ``||v|| <= pi`` (seed eq. 4).

    For ``||v|| > pi``, ``v <- (1 - 2 pi / ||v|| * ceil((||v|| - pi) / (2 pi))) v``; other
    vectors are unchanged. The deparameterized vector changes at most by sign.

    Args:
        v: parameter vectors, shape ``(*, m)``.

    Returns:
        Wrapped parameter vectors, shape ``(*, m)``.

    Jacobian:
        ``torch_imgeom.jacobians.normalize_homogeneous_parameter(v)`` returns ``(v', J)``
        with ``J`` of shape ``(*, m, m)``: ``f I + (2 pi k / ||v||^3) v v^T`` where it wraps
        (``f`` the factor above, ``k`` the ceiling), ``I`` elsewhere.

    Example:
        >>> import torch, torch_imgeom
        >>> torch_imgeom.normalize_homogeneous_parameter(torch.tensor([3.0, 4.0]))
        tensor([-0.7699, -1.0265])
    """
    return _dispatch.apply("normalize_homogeneous_parameter", v)
