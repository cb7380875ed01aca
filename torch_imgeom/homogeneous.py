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

from . import _reference
from ._checks import Arg
from ._linalg import dot, eye_like, outer
from ._op import Edge, Op
from ._series import atan_sqrt_ratio, cos_sq_arg, sinc_deriv_over_x, sinc_sq_arg, x_minus_sin_over_cube

# --- parameterization ----------------------------------------------------------------


def _power_of_two_scale(v_bar: torch.Tensor) -> torch.Tensor:
    """2^k with max |v_bar_i| / 2^k in [1, 2), ``(*, 1)``: dividing by it is exact.

    The parameterization does not depend on the scale of v_bar, but its squares do: without
    this, scales of 1e-160 or 1e160 (float64), 1e-23 or 1e20 (float32) under- or overflow.
    """
    largest = v_bar.detach().abs().amax(dim=-1, keepdim=True)
    return torch.exp2(torch.floor(torch.log2(largest)))


def _parameterization_parts(v_bar: torch.Tensor) -> dict[str, torch.Tensor]:
    """Sign-flipped, rescaled (a, b) and the scalars of v = 2 g b, each ``(*, 1)`` but b.

    Every quantity is of ``u = v_bar / scale``; derivatives against v_bar divide by scale.
    """
    scale = _power_of_two_scale(v_bar)
    u = v_bar / scale
    sign = torch.where(u[..., :1] < 0, -1.0, 1.0).to(u.dtype)
    a = sign * u[..., :1]
    b = sign * u[..., 1:]
    a_sq = a * a
    b_sq = dot(b, b)
    # g = phi / ||b||. Where ||b|| <= a it is atan(sqrt(t)) / sqrt(t) / a with t = (||b||/a)^2,
    # smooth as b -> 0 (a -> 1 for unit input); elsewhere ||b|| >= ||u|| / sqrt(2) > 0.
    near = b_sq <= a_sq
    one = torch.ones_like(a)
    a_safe = torch.where(near, a, one)
    ratio = torch.where(near, b_sq, torch.zeros_like(b_sq)) / (a_safe * a_safe)
    g_near = atan_sqrt_ratio(ratio)
    b_norm_far = torch.sqrt(torch.where(near, one, b_sq))
    phi_far = torch.atan2(b_norm_far, a)
    g = torch.where(near, g_near / a_safe, phi_far / b_norm_far)
    phi_sq = torch.where(near, ratio * g_near * g_near, phi_far * phi_far)
    return {"scale": scale, "sign": sign, "b": b, "g": g, "phi_sq": phi_sq, "rho_sq": a_sq + b_sq}


def parameterize_value(v_bar: torch.Tensor) -> torch.Tensor:
    """v = 2 atan2(||b||, a) b / ||b|| after the sign flip."""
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
    # d v / d(a, b) = sign * [ -2 b / rho^2 | 2 g I - 2 (E / rho^3) b b^T ], then / scale.
    jac_a = -2.0 * b / parts["rho_sq"]
    jac_b = 2.0 * g.unsqueeze(-1) * eye_like(b, m, b.shape[:-1]) - 2.0 * _curvature_term(parts).unsqueeze(-1) * outer(
        b, b
    )
    jac = (sign / parts["scale"]).unsqueeze(-1) * torch.cat([jac_a.unsqueeze(-1), jac_b], dim=-1)
    return 2.0 * g * b, jac


def _parameterize_vjp(grad: torch.Tensor, _needs: Sequence[bool], v_bar: torch.Tensor) -> tuple[torch.Tensor]:
    parts = _parameterization_parts(v_bar)
    sign, b = parts["sign"], parts["b"]
    b_dot_g = dot(b, grad)
    grad_a = -2.0 * b_dot_g / parts["rho_sq"]
    grad_b = 2.0 * parts["g"] * grad - 2.0 * _curvature_term(parts) * b_dot_g * b
    return ((sign / parts["scale"]) * torch.cat([grad_a, grad_b], dim=-1),)


# --- deparameterization --------------------------------------------------------------


def deparameterize_value(v: torch.Tensor) -> torch.Tensor:
    """(cos(||v||/2), sinc(||v||/2)/2 v)."""
    theta_sq = dot(v, v)
    a = cos_sq_arg(0.25 * theta_sq)  # cos(theta / 2), smooth in theta^2: no sqrt at v = 0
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
    return deparameterize_value(v), torch.cat([jac_a, jac_b], dim=-2)


def _deparameterize_vjp(grad: torch.Tensor, _needs: Sequence[bool], v: torch.Tensor) -> tuple[torch.Tensor]:
    theta_sq = dot(v, v)
    half_sinc = sinc_sq_arg(0.25 * theta_sq)
    grad_a, grad_b = grad[..., :1], grad[..., 1:]
    return (
        -0.25 * half_sinc * grad_a * v
        + 0.5 * half_sinc * grad_b
        + 0.125 * sinc_deriv_over_x(0.25 * theta_sq) * dot(v, grad_b) * v,
    )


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


def normalize_value(v: torch.Tensor) -> torch.Tensor:
    """The wrap of eq. 4."""
    return _wrap_scalars(v)[0] * v


def _normalize_jacobians(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    factor, slope = _wrap_scalars(v)
    jac = factor.unsqueeze(-1) * eye_like(v, v.shape[-1], v.shape[:-1]) + slope.unsqueeze(-1) * outer(v, v)
    return factor * v, jac


def _normalize_vjp(grad: torch.Tensor, _needs: Sequence[bool], v: torch.Tensor) -> tuple[torch.Tensor]:
    factor, slope = _wrap_scalars(v)
    return (factor * grad + slope * dot(v, grad) * v,)


def _normalize_jvp(tangents: Sequence[torch.Tensor | None], v: torch.Tensor) -> torch.Tensor:
    return _normalize_vjp(tangents[0], (True,), v)[0]  # type: ignore[arg-type]  # J is symmetric


# --- independent references and verification data -----------------------------------


def _reference_deparameterize(v: torch.Tensor) -> torch.Tensor:
    """exp of the skew generator [[0, -v^T/2], [v/2, 0]] applied to e_1: the same great
    circle as eq. 5, computed by a matrix exponential."""
    half = 0.5 * v
    zero = torch.zeros_like(v[..., :1])
    top = torch.cat([zero, -half], dim=-1).unsqueeze(-2)
    rest = torch.cat([half.unsqueeze(-1), torch.zeros_like(half.unsqueeze(-1) * half.unsqueeze(-2))], dim=-1)
    gen = torch.cat([top, rest], dim=-2)
    return torch.linalg.matrix_exp(gen)[..., :, 0]


def _reference_parameterize(v_bar: torch.Tensor) -> torch.Tensor:
    """Eq. 3 as printed, after scaling to unit norm and a >= 0 (undefined at b = 0)."""
    unit = v_bar / torch.sqrt((v_bar * v_bar).sum(-1, keepdim=True))
    unit = torch.where(unit[..., :1] < 0, -unit, unit)
    a, b = unit[..., 0], unit[..., 1:]
    half = torch.acos(a.clamp(-1.0, 1.0))
    return (2.0 / _reference.sinc(half)).unsqueeze(-1) * b


def _reference_normalize(v: torch.Tensor) -> torch.Tensor:
    n = torch.sqrt((v * v).sum(-1, keepdim=True))
    k = torch.ceil((n - math.pi) / (2 * math.pi))
    return torch.where(n > math.pi, (1 - 2 * math.pi / n * k) * v, v)


def _uniform(gen: torch.Generator, shape: Sequence[int], lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(tuple(shape), generator=gen, dtype=torch.float64)


def _normal(gen: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(shape, generator=gen, dtype=torch.float64)


def _sample_parameterize(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    # Nonzero vectors of any scale; a kept away from 0, where the sign flip makes the map
    # jump between antipodes (tested on its own).
    v = _normal(gen, *b[0], 4)
    a = torch.where(_normal(gen, *b[0]) < 0, -1.0, 1.0) * _uniform(gen, b[0], 0.3, 2.0)
    scale = _uniform(gen, (*b[0], 1), 0.5, 3.0)
    return (scale * torch.cat([a.unsqueeze(-1), v[..., 1:]], dim=-1),)


def _sample_deparameterize(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    return (_normal(gen, *b[0], 3) * _uniform(gen, (*b[0], 1), 0.2, 2.5),)


def _sample_normalize(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    # Norms in (0.2, 12), away (by >= 0.1) from the jumps of the wrap at (2k + 1) pi.
    direction = _normal(gen, *b[0], 3)
    direction = direction / torch.linalg.vector_norm(direction, dim=-1, keepdim=True)
    turns = torch.randint(0, 2, b[0], generator=gen).to(torch.float64)
    offset = _uniform(gen, b[0], 0.2, 2 * math.pi - 0.3)
    offset = torch.where(offset > math.pi - 0.1, offset + 0.2, offset)  # skip (pi - 0.1, pi + 0.1)
    norm = 2 * math.pi * turns + offset
    return (norm.unsqueeze(-1) * direction,)


def _edges_parameterize() -> tuple[Edge, ...]:
    edge = torch.tensor(
        [
            [1.0, 0.0, 0.0, 0.0],  # b = 0: a = 1
            [1.0, 1e-12, 0.0, -1e-12],
            [1.0, 1e-8, 2e-8, 0.0],
            [-2.0, 1e-4, 0.0, 3e-4],  # a < 0: sign flip
            [1e-3, 1.0, 2.0, 0.5],  # a near 0 (a = 0 itself is where the sign flips)
            [-1e-3, 1.0, -1.0, 2.0],
            [1e3, 2e3, -1e3, 5e2],  # large scale
        ],
        dtype=torch.float64,
    )
    gen = torch.Generator().manual_seed(2)
    return (
        Edge("a->1, a->0, scale", (edge.float().double(),)),
        Edge("random", (_normal(gen, 5, 3).float().double(),)),
    )


def _edges_deparameterize() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(3)
    norms = torch.tensor([0.0, 1e-12, 1e-8, 1e-4, 0.5, 1.0, 2.0, math.pi, 4.0, 2 * math.pi, 10.0])
    dirs = torch.nn.functional.normalize(_normal(gen, len(norms), 3), dim=-1)
    return (Edge("norms 0..10", ((dirs * norms.double().unsqueeze(-1)).float().double(),)),)


def _edges_normalize() -> tuple[Edge, ...]:
    gen = torch.Generator().manual_seed(9)
    # Away from the jumps at ||v|| = pi, 3 pi, ... where the wrap is discontinuous.
    norms = torch.tensor([0.5, 2.0, 3.0, 3.5, 5.0, 7.0, 10.0, 100.0])
    dirs = torch.nn.functional.normalize(_normal(gen, len(norms), 2), dim=-1)
    return (Edge("norms 0.5..100", ((dirs * norms.double().unsqueeze(-1)).float().double(),)),)


# --- the ops ----------------------------------------------------------------------------

PARAMETERIZE_HOMOGENEOUS = Op(
    name="parameterize_homogeneous",
    args=(Arg("v_bar", ("n",)),),
    out=lambda sizes: (sizes["n"] - 1,),
    min_sizes={"n": 2},
    value=parameterize_value,
    vjp=_parameterize_vjp,
    jacobians=_parameterize_jacobians,
    reference=_reference_parameterize,
    sample=_sample_parameterize,
    edges=_edges_parameterize(),
    cpp=True,
    jacobians_doc="""Parameters of homogeneous vectors and the Jacobian of eq. 3.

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
    """,
)

DEPARAMETERIZE_HOMOGENEOUS = Op(
    name="deparameterize_homogeneous",
    args=(Arg("v", ("n-1",)),),
    out=lambda sizes: (sizes["n-1"] + 1,),
    min_sizes={"n-1": 1},
    value=deparameterize_value,
    vjp=_deparameterize_vjp,
    jacobians=_deparameterize_jacobians,
    reference=_reference_deparameterize,
    sample=_sample_deparameterize,
    edges=_edges_deparameterize(),
    cpp=True,
    jacobians_doc="""Unit vectors from parameters and the Jacobian of eq. 5 (eq. 6, corrected).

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
    """,
)

NORMALIZE_HOMOGENEOUS_PARAMETER = Op(
    name="normalize_homogeneous_parameter",
    args=(Arg("v", ("m",)),),
    out=("m",),
    min_sizes={"m": 1},
    value=normalize_value,
    vjp=_normalize_vjp,
    jvp=_normalize_jvp,
    jacobians=_normalize_jacobians,
    reference=_reference_normalize,
    sample=_sample_normalize,
    edges=_edges_normalize(),
    cpp=True,
    k32=64.0,
    jacobians_doc="""The wrap of eq. 4 and its Jacobian.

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
    """,
)


def parameterize_homogeneous(v_bar: torch.Tensor) -> torch.Tensor:
    """Minimal parameterization of homogeneous n-vectors (seed section 2, eq. 3).

    Any nonzero finite ``v_bar = (a, b)`` is accepted, of any scale (1e-300 to 1e300 in
    float64): it is taken up to scale and sign (flipped so that ``a >= 0``), and mapped to
    ``v = 2 atan2(||b||, a) b / ||b||``, which equals eq. 3 for unit input and has
    ``||v|| <= pi``. Accurate and smooth as ``a -> 1`` (``b -> 0``) and as ``a -> 0``. A zero
    vector gives nan.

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
    return PARAMETERIZE_HOMOGENEOUS(v_bar)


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
    return DEPARAMETERIZE_HOMOGENEOUS(v)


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
    return NORMALIZE_HOMOGENEOUS_PARAMETER(v)
