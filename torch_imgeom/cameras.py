"""COLMAP's 18 camera models (COLMAP 4.2, ``src/colmap/sensor/models``), as ops of the registry.

A model is one ``Model`` declaration: its COLMAP name and id, its parameter names in COLMAP's
order, how many focal lengths it has, its kind and its distortion with the distortion's
Jacobians. From that record come, for every model:

- ``project_<model>(params (*, P), X (*, 3)) -> (*, 2)`` pixels: COLMAP's ``ImgFromCam`` (with
  its cheirality test: nan where the point is not at a projectable depth), an op of the registry
  whose backward and Jacobians are analytic;
- ``unproject_<model>(params (*, P), x (*, 2)) -> (*, 3)``: the point ``(u, v, 1)`` on the z = 1
  plane that projects to ``x`` (COLMAP's ``CamFromImg`` with 1 appended), nan where there is none;
  found by Newton's method on the projection and differentiated by the implicit function
  theorem (never through the iterations): with ``J_u`` the projection's Jacobian in ``(u, v)`` and
  ``J_p`` in the parameters at the solution, ``d(u, v)/dx = J_u^-1`` and ``d(u, v)/dp = -J_u^-1 J_p``;
- ``Model.unproject_ray``: the unit ray (COLMAP's ``CamRayFromImg``), ``Model.project_jacobians``.

Kinds (COLMAP's base classes): ``"pinhole"``: ``u = (X/Z, Y/Z)``, then the distortion;
``"fisheye"``: ``u`` taken to the fisheye plane ``u atan(|u|) / |u|`` (its norm is the angle
from the axis), then the distortion; ``"custom"``: the model maps ``X`` itself (FOV's is a
distortion of the pinhole plane; division, EUCM and equirectangular are their own maps). Pixels:
``f * m + c`` with one or two focal lengths, except equirectangular (``params = (W, H)``).

Validity, as COLMAP: a pinhole, fisheye or FOV point needs ``Z >= eps`` (``eps`` = 2.2e-16, every
dtype), EUCM also ``alpha rho + (1 - alpha) Z >= eps``, division ``Z^2 - 4 k |(X, Y)|^2 >= 0``,
equirectangular any direction but 0. An unprojection is nan where Newton does not converge or
the model has no z = 1 point (equirectangular rays with ``z <= eps``). Where the value is nan
the derivatives are nan, never zeros.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from . import _backend, _cpp
from ._checks import Arg
from ._function import traced
from ._op import REGISTRY, Edge, Op


def _eps() -> float:
    """``EPS`` as a literal, for the formulas. Dynamo (``specialize_float=False``) makes a global
    float a graph input, and two autograd.Function subgraphs of one graph that read it failed
    ("lift_tracked_freevar_to_input should not be called on root SubgraphTracer"): two camera
    ops in one ``torch.compile(dynamic=True)`` graph. A function's literal is a constant."""
    return 2.220446049250313e-16


#: COLMAP's ``std::numeric_limits<double>::epsilon()``: its depth and radius thresholds.
EPS = _eps()


#: ``distortion(k (*, K), u (*, 2)) -> (m (*, 2), J_u (*, 2, 2), J_k (*, 2, K))``: the distorted
#: point (not the offset) and its Jacobians in ``u`` and in the model's extra parameters ``k``.
Distortion = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
#: ``camera_map(k, X (*, 3)) -> (m (*, 2), J_X (*, 2, 3), J_k (*, 2, K), valid (*,))`` of a custom model.
CameraMap = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]


def _eye2(like: torch.Tensor) -> torch.Tensor:
    return torch.eye(2, dtype=like.dtype, device=like.device).expand(*like.shape[:-1], 2, 2)


def _outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a.unsqueeze(-1) * b.unsqueeze(-2)


# --- distortion pieces: each returns its value and Jacobians in u (and in its coefficients) ---


def _radial_scale(u: torch.Tensor, s: torch.Tensor, ds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``u s(r2)`` and its Jacobian ``s I + 2 s'(r2) u u^T`` (``s``, ``ds``: ``(*, 1)``)."""
    return u * s, s.unsqueeze(-1) * _eye2(u) + 2.0 * ds.unsqueeze(-1) * _outer(u, u)


def _polynomial(r2: torch.Tensor, coefficients: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, list]:
    """``s = 1 + sum_i c_i r2^(i+1)``, ``ds/dr2`` and the powers ``r2^(i+1)`` (each ``ds/dc_i``)."""
    s, ds, powers = torch.ones_like(r2), torch.zeros_like(r2), []
    power = torch.ones_like(r2)
    for i, c in enumerate(coefficients):
        ds = ds + (i + 1) * c * power
        power = power * r2
        s = s + c * power
        powers.append(power)
    return s, ds, powers


def _tangential(u: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """OpenCV's decentering term ``(2 p1 u v + p2 (r2 + 2 u^2), 2 p2 u v + p1 (r2 + 2 v^2))``: value,
    Jacobian in u, and its columns for p1 and p2."""
    x, y = u[..., :1], u[..., 1:]
    r2 = x * x + y * y
    value = torch.cat([2 * p1 * x * y + p2 * (r2 + 2 * x * x), 2 * p2 * x * y + p1 * (r2 + 2 * y * y)], -1)
    J = torch.stack(
        [
            torch.cat([2 * p1 * y + 6 * p2 * x, 2 * p1 * x + 2 * p2 * y], -1),
            torch.cat([2 * p2 * y + 2 * p1 * x, 2 * p2 * x + 6 * p1 * y], -1),
        ],
        -2,
    )
    return value, J, torch.cat([2 * x * y, r2 + 2 * y * y], -1), torch.cat([r2 + 2 * x * x, 2 * x * y], -1)


def _radial_distortion(k: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``u (1 + k_1 r2 + k_2 r2^2 + ...)``: SIMPLE_RADIAL, RADIAL and their fisheye twins, OPENCV_FISHEYE."""
    r2 = (u * u).sum(-1, keepdim=True)
    s, ds, powers = _polynomial(r2, [k[..., i : i + 1] for i in range(k.shape[-1])])
    m, J_u = _radial_scale(u, s, ds)
    return m, J_u, torch.stack([u * p for p in powers], -1)


def _opencv_distortion(k: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """OPENCV ``k1, k2, p1, p2``: radial (two terms) plus decentering."""
    m, J_u, J_radial = _radial_distortion(k[..., :2], u)
    t, J_t, J_p1, J_p2 = _tangential(u, k[..., 2:3], k[..., 3:4])
    return m + t, J_u + J_t, torch.cat([J_radial, J_p1.unsqueeze(-1), J_p2.unsqueeze(-1)], -1)


def _full_opencv_distortion(k: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """FULL_OPENCV ``k1, k2, p1, p2, k3, k4, k5, k6``: the rational radial factor
    ``(1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)`` plus decentering."""
    r2 = (u * u).sum(-1, keepdim=True)
    num, dnum, num_powers = _polynomial(r2, [k[..., 0:1], k[..., 1:2], k[..., 4:5]])
    den, dden, den_powers = _polynomial(r2, [k[..., 5:6], k[..., 6:7], k[..., 7:8]])
    s = num / den
    m, J_u = _radial_scale(u, s, (dnum * den - num * dden) / (den * den))
    t, J_t, J_p1, J_p2 = _tangential(u, k[..., 2:3], k[..., 3:4])
    numerator = [u * p / den for p in num_powers]  # d/dk1, dk2, dk3
    denominator = [-u * s * p / den for p in den_powers]  # d/dk4, dk5, dk6
    J_k = torch.stack([numerator[0], numerator[1], J_p1, J_p2, numerator[2], *denominator], -1)
    return m + t, J_u + J_t, J_k


def _thin_prism_fisheye_distortion(k: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """THIN_PRISM_FISHEYE ``k1, k2, p1, p2, k3, k4, sx1, sy1``: radial (four terms), decentering and
    the thin prism ``(sx1 r2, sy1 r2)``."""
    m, J_u, J_radial = _radial_distortion(torch.cat([k[..., 0:2], k[..., 4:6]], -1), u)
    t, J_t, J_p1, J_p2 = _tangential(u, k[..., 2:3], k[..., 3:4])
    r2 = (u * u).sum(-1, keepdim=True)
    s = k[..., 6:8]  # (sx1, sy1)
    J_prism = 2.0 * _outer(s, u)
    zero = torch.zeros_like(r2)
    J_k = torch.stack(
        [
            J_radial[..., 0],
            J_radial[..., 1],
            J_p1,
            J_p2,
            J_radial[..., 2],
            J_radial[..., 3],
            torch.cat([r2, zero], -1),
            torch.cat([zero, r2], -1),
        ],
        -1,
    )
    return m + t + s * r2, J_u + J_t + J_prism, J_k


def _rad_tan_thin_prism_distortion(k: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """RAD_TAN_THIN_PRISM_FISHEYE ``k0..k5, p0, p1, s0..s3`` (Aria's Fisheye624): ``x = u (1 + k0 t2 +
    ... + k5 t2^6)``, then decentering and a thin prism ``(s0 r2 + s1 r4, s2 r2 + s3 r4)`` of x."""
    x, J_xu, J_xk = _radial_distortion(k[..., 0:6], u)
    # decentering with OpenCV's (p1, p2) = (p1, p0) of this model
    t, J_t, J_tp1, J_tp0 = _tangential(x, k[..., 7:8], k[..., 6:7])
    r2 = (x * x).sum(-1, keepdim=True)
    s0, s1, s2, s3 = (k[..., i : i + 1] for i in range(8, 12))
    prism = torch.cat([s0 * r2 + s1 * r2 * r2, s2 * r2 + s3 * r2 * r2], -1)
    slopes = torch.cat([s0 + 2 * s1 * r2, s2 + 2 * s3 * r2], -1)
    J_prism = 2.0 * _outer(slopes, x)
    J_mx = _eye2(x) + J_t + J_prism
    zero = torch.zeros_like(r2)
    J_k = torch.cat(
        [
            J_mx @ J_xk,
            torch.stack(
                [
                    J_tp0,
                    J_tp1,
                    torch.cat([r2, zero], -1),
                    torch.cat([r2 * r2, zero], -1),
                    torch.cat([zero, r2], -1),
                    torch.cat([zero, r2 * r2], -1),
                ],
                -1,
            ),
        ],
        -1,
    )
    return x + t + prism, J_mx @ J_xu, J_k


def _atan_slope(z: torch.Tensor) -> torch.Tensor:
    """``(z / (1 + z^2) - atan(z)) / z^3`` without the cancellation at small z: below 0.2 its series
    ``sum_k>=1 (-1)^k 2k / (2k + 1) z^(2k - 2)`` to k = 14 (the first omitted term, 28/29 z^26 <
    7e-19, is below float64's rounding of the -2/3 it corrects). The ``g'(r) / r`` of
    ``g = atan(r) / r`` (fisheye) and FOV's radial slope."""
    small = z.abs() < 0.2
    zs = torch.where(small, torch.ones_like(z), z)
    z2 = torch.where(small, z * z, torch.zeros_like(z))
    series = torch.zeros_like(z)
    for k in range(14, 0, -1):  # Horner, from the highest power
        series = series * z2 + (-1) ** k * 2 * k / (2 * k + 1)
    direct = (zs / (1 + zs * zs) - torch.atan(zs)) / (zs * zs * zs)
    return torch.where(small, series, direct)


def _fov_factor(r2: torch.Tensor, omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """FOV's ``F(r2, omega)`` with ``m = u F`` and its partials, in COLMAP's three branches: omega^2 <
    1e-4 (COLMAP uses the series of its *undistortion* there, in both directions), r2 < 1e-4 (a
    series in r2) and ``atan(2 r tan(omega / 2)) / (r omega)``."""
    o2 = omega * omega
    small_omega, small_r = o2 < 1e-4, r2 < 1e-4
    # the branches on safe inputs, so that no branch's nan reaches the others' derivatives
    w = torch.where(small_omega, torch.ones_like(omega), omega)
    t = torch.tan(w / 2)
    dt = (1 + t * t) / 2
    F1, F1_r2, F1_w = o2 * r2 / 3 - o2 / 12 + 1, o2 / 3 + 0 * r2, 2 * omega * (r2 / 3 - 1 / 12)
    # The omega-derivatives are small differences of O(1 / omega) terms: written with
    # E = 1 + t^2 - 2 t / omega (~ omega^2 / 6) and _atan_slope, which cancel nothing.
    E = 1 + t * t - 2 * t / w
    F2 = (6 * t - 8 * r2 * t**3) / (3 * w)
    F2_r2 = -8 * t**3 / (3 * w) + 0 * r2
    F2_w = (3 * E - r2 * t * t * (24 * dt - 8 * t / w)) / (3 * w)
    rs = torch.sqrt(torch.where(small_r, torch.ones_like(r2), r2))
    q = 1 + 4 * rs * rs * t * t
    F3 = torch.atan(2 * rs * t) / (rs * w)
    # dF/dr2 = (2t)^3 h(2 r t) / (2 omega), h = _atan_slope: no cancellation as r -> 0
    F3_r2 = 4 * t**3 * _atan_slope(2 * rs * t) / w
    z = 2 * rs * t
    F3_w = (E / q + (2 * t / w) * z * z * _atan_slope(z)) / w
    pick = [small_omega, ~small_omega & small_r]
    F = torch.where(pick[0], F1, torch.where(pick[1], F2, F3))
    F_r2 = torch.where(pick[0], F1_r2, torch.where(pick[1], F2_r2, F3_r2))
    F_w = torch.where(pick[0], F1_w, torch.where(pick[1], F2_w, F3_w))
    return F, F_r2, F_w


def _fov_distortion(k: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r2 = (u * u).sum(-1, keepdim=True)
    # in float64 whatever the dtype: dF/domega is O(omega) from terms O(1), so float32 would leave
    # it an absolute eps32 (1e-4 px / rad, 1000 eps of the entry); cast back after
    F, F_r2, F_w = (t.to(u.dtype) for t in _fov_factor(r2.double(), k.double()))
    m, J_u = _radial_scale(u, F, F_r2)
    return m, J_u, (u * F_w).unsqueeze(-1)


def _fov_start(k: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Newton's start for FOV: the inverse of ``atan(2 r tan(omega / 2)) / omega`` in closed form,
    ``target tan(r omega) / (2 r tan(omega / 2))`` (COLMAP's undistortion), where it exists
    (``omega^2 >= 1e-4``, ``0 < r omega < pi / 2``), in float64 as the factor; else the target.
    Newton from there reaches the projection's own inverse (its series branches included) in a
    step or two, where from the target it takes about eight (each a tan and an atan)."""
    with torch.no_grad():
        r = torch.linalg.vector_norm(target.double(), dim=-1, keepdim=True)
        w = k[..., :1].double()
        rw = r * w
        ok = (w * w >= 1e-4) & (rw > 0) & (rw < math.pi / 2)
        r, w = torch.where(ok, r, 1.0), torch.where(ok, w, 1.0)
        factor = torch.where(ok, torch.tan(r * w) / (2 * r * torch.tan(w / 2)), 1.0)
        return target * factor.to(target.dtype)


#: Newton's start of a distortion's inverse where it has a better one than the distorted point:
#: ``(distortion, start)`` pairs, found by identity (a dict keyed by functions made Dynamo's guards
#: fail on the frame that created them).
_NEWTON_STARTS: tuple[tuple[Callable, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]], ...] = (
    (_fov_distortion, _fov_start),
)


def _newton_start(distortion: Distortion, k: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    for owner, start in _NEWTON_STARTS:
        if owner is distortion:
            return start(k, target)
    return target


# --- the planes before the distortion -----------------------------------------------------


def _pinhole_plane(X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(X/Z, Y/Z)`` and its Jacobian ``[[1/Z, 0, -X/Z^2], [0, 1/Z, -Y/Z^2]]``."""
    iz = 1.0 / X[..., 2:]
    u = X[..., :2] * iz
    zero = torch.zeros_like(iz)
    J = torch.stack([torch.cat([iz, zero, -u[..., :1] * iz], -1), torch.cat([zero, iz, -u[..., 1:] * iz], -1)], -2)
    return u, J


def _fisheye_plane(u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """COLMAP's ``FisheyeFromNormal``: ``u atan(r) / r`` (``u`` itself for ``r <= eps``), and its
    Jacobian ``g I + (g'(r) / r) u u^T`` with ``g = atan(r) / r``."""
    r2 = (u * u).sum(-1, keepdim=True)
    big = r2 > _eps() * _eps()
    r = torch.sqrt(torch.where(big, r2, torch.ones_like(r2)))
    # g by its series below r^2 = 1e-4 (first omitted term r^8 / 9 < 1.2e-17): the same value,
    # and autograd's derivatives of it (the tests' reference) stay accurate near the axis, where
    # those of atan(r) / r cancel (2nd derivatives off by ~eps / r^4)
    near = r2 < 1e-4
    series = 1 - r2 / 3 + r2 * r2 / 5 - r2 * r2 * r2 / 7
    g = torch.where(near, series, torch.where(big, torch.atan(r) / r, torch.ones_like(r)))
    slope = torch.where(big, _atan_slope(r), torch.zeros_like(r))  # g'(r) / r
    return u * g, g.unsqueeze(-1) * _eye2(u) + slope.unsqueeze(-1) * _outer(u, u)


def _normal_from_fisheye(uu: torch.Tensor) -> torch.Tensor:
    """COLMAP's ``NormalFromFisheye``: ``uu tan(theta) / theta``, ``theta = |uu|`` (the inverse of
    ``_fisheye_plane`` for ``theta < pi / 2``)."""
    theta = torch.sqrt((uu * uu).sum(-1, keepdim=True))
    tct = theta * torch.cos(theta)
    ok = tct > _eps()
    return torch.where(ok, uu * torch.sin(theta) / torch.where(ok, tct, torch.ones_like(tct)), uu)


# --- custom models ----------------------------------------------------------------------


def _division_map(k: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """DIVISION: ``m = r (X, Y)``, ``r = 2 / (Z + sqrt(Z^2 - 4 k rho^2))``, valid where the
    square root is real (no depth test: COLMAP's)."""
    xy, Z = X[..., :2], X[..., 2:]
    rho2 = (xy * xy).sum(-1, keepdim=True)
    disc2 = Z * Z - 4 * rho2 * k
    valid = (disc2 >= 0).squeeze(-1)
    D = torch.sqrt(torch.where(disc2 >= 0, disc2, torch.ones_like(disc2)))
    s = Z + D
    r = 2 / s
    dr_ds = -r / s
    # ds/dX = -4 k X / D, ds/dY = -4 k Y / D, ds/dZ = 1 + Z / D, ds/dk = -2 rho2 / D
    ds_dxy = -4 * k * xy / D
    ds_dZ = 1 + Z / D
    dr = dr_ds * torch.cat([ds_dxy, ds_dZ], -1)  # (*, 3)
    J_X = r.unsqueeze(-1) * torch.cat([_eye2(xy), torch.zeros_like(xy).unsqueeze(-1)], -1) + _outer(xy, dr)
    J_k = (xy * dr_ds * (-2 * rho2 / D)).unsqueeze(-1)
    return xy * r, J_X, J_k, valid


def _eucm_map(k: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """EUCM ``alpha, beta``: ``m = (X, Y) / (alpha rho + (1 - alpha) Z)``,
    ``rho = sqrt(beta (X^2 + Y^2) + Z^2)``; valid for ``Z >= eps``, ``rho^2 >= 0``, ``den >= eps``."""
    alpha, beta = k[..., :1], k[..., 1:2]
    xy, Z = X[..., :2], X[..., 2:]
    rho2 = beta * (xy * xy).sum(-1, keepdim=True) + Z * Z
    rho = torch.sqrt(torch.where(rho2 >= 0, rho2, torch.ones_like(rho2)))
    den = alpha * rho + (1 - alpha) * Z
    valid = ((Z >= _eps()) & (rho2 >= 0) & (den >= _eps())).squeeze(-1)  # noqa: SIM300 (Z is the tensor)
    m = xy / den
    dden = torch.cat([alpha * beta * xy / rho, alpha * Z / rho + (1 - alpha)], -1)  # d den / dX
    J_X = torch.cat([_eye2(xy), torch.zeros_like(xy).unsqueeze(-1)], -1) / den.unsqueeze(-1) - _outer(m / den, dden)
    dden_dk = torch.cat([rho - Z, alpha * (xy * xy).sum(-1, keepdim=True) / (2 * rho)], -1)
    J_k = -_outer(m / den, dden_dk)
    return m, J_X, J_k, valid


def _equirectangular_map(
    k: torch.Tensor, X: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """EQUIRECTANGULAR ``W, H``: ``x = (atan2(X, Z) / (2 pi) + 1/2) W``, ``y = (1/2 - atan2(-Y,
    sqrt(X^2 + Z^2)) / pi) H``; every direction but 0. Its ``m`` is the pixel itself."""
    W, H = k[..., :1], k[..., 1:2]
    x, y, z = X[..., :1], X[..., 1:2], X[..., 2:]
    h2 = x * x + z * z
    h = torch.sqrt(h2)
    valid = (h + y.abs() >= _eps()).squeeze(-1)
    theta, phi = torch.atan2(x, z), torch.atan2(-y, h)
    a, b = theta / (2 * math.pi) + 0.5, 0.5 - phi / math.pi
    dtheta = torch.cat([z / h2, torch.zeros_like(z), -x / h2], -1)
    q = h2 + y * y
    dphi = torch.cat([y * x / (h * q), -h / q, y * z / (h * q)], -1)  # d phi/dh = y / q, dh = (x, 0, z) / h
    J_X = torch.stack([W * dtheta / (2 * math.pi), -H * dphi / math.pi], -2)
    zero = torch.zeros_like(a)
    J_k = torch.stack([torch.cat([a, zero], -1), torch.cat([zero, b], -1)], -2)
    return torch.cat([a * W, b * H], -1), J_X, J_k, valid


# --- the declaration --------------------------------------------------------------------


@dataclass(frozen=True)
class Model:
    """One COLMAP camera model.

    Attributes:
        name: COLMAP's name (``"OPENCV"``).
        model_id: COLMAP's ``CameraModelId``.
        params: parameter names in COLMAP's order.
        focal: number of focal lengths (1: ``f``, 2: ``fx, fy``; 0: none).
        kind: ``"pinhole"``, ``"fisheye"`` or ``"custom"`` (see the module docstring).
        distortion: the distortion of the pinhole or fisheye plane (``Distortion``), or None.
        camera_map: a custom model's map of the camera point (``CameraMap``).
        sample: ranges ``name -> (lo, hi)`` of random, well-behaved parameters (tests).
    """

    name: str
    model_id: int
    params: tuple[str, ...]
    focal: int
    kind: str
    distortion: Distortion | None = None
    camera_map: CameraMap | None = None
    sample: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def num_params(self) -> int:
        return len(self.params)

    def default_params(
        self, focal_length: float, width: int, height: int, dtype: torch.dtype = torch.float64
    ) -> torch.Tensor:
        """COLMAP's ``InitializeParams``: focal lengths ``focal_length``, the principal point at the
        image center, extras 0 (FOV's omega 1e-2, EUCM's (alpha, beta) = (0, 1); equirectangular's
        ``(width, height)``), shape ``(P,)``."""
        if self.name == "EQUIRECTANGULAR":
            return torch.tensor([float(width), float(height)], dtype=dtype)
        values = [focal_length] * self.focal + [width / 2, height / 2] + [0.0] * (self.num_params - self.focal - 2)
        if self.name == "FOV":
            values[-1] = 1e-2
        if self.name == "EUCM":
            values[-2:] = [0.0, 1.0]
        return torch.tensor(values, dtype=dtype)

    @property
    def spec(self) -> Spec:
        """What the math needs of the model, as a named tuple (torch.compile traces those)."""
        return Spec(self.name, self.focal, self.kind, self.distortion, self.camera_map)

    def project_jacobians(
        self, params: torch.Tensor, X: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(x (*, 2), J_params (*, 2, P), J_X (*, 2, 3))`` on the torch path (no validation)."""
        return _project_jacobians(self.spec, params, X)

    def project_value(self, params: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        return _project_jacobians(self.spec, params, X)[0]

    def unproject_value(self, params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The z = 1 point ``(u, v, 1)`` that projects to ``x`` (nan where there is none), not
        differentiable by the implicit function theorem (``unproject`` is)."""
        return _unproject_value(self.spec, params, x)

    def unproject_jacobians(
        self, params: torch.Tensor, x: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(U (*, 3), J_params (*, 3, P), J_x (*, 3, 2))`` (implicit function theorem)."""
        U, J_params, J_x = self.unproject_op.explicit_jacobians(params, x)
        return U, J_params, J_x

    def unproject_ray(self, params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Unit rays ``(*, 3)`` (COLMAP's ``CamRayFromImg``): the z = 1 point normalized;
        equirectangular's ray of any pixel. Differentiable (through ``unproject``)."""
        if self.name == "EQUIRECTANGULAR":
            return _equirectangular_ray(params, x)
        U = self.unproject(params, x)
        return U / torch.linalg.vector_norm(U, dim=-1, keepdim=True)

    # The ops (set by _declare).
    project_op: Op = field(default=None, repr=False, compare=False)  # type: ignore[assignment]
    unproject_op: Op = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    def project(self, params: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        """Pixels ``(*, 2)`` of camera points ``X (*, 3)`` (COLMAP's ``ImgFromCam``)."""
        return self.project_op(params, X)

    def unproject(self, params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The z = 1 point ``(*, 3)`` of pixels ``x (*, 2)`` (COLMAP's ``CamFromImg``, 1 appended)."""
        return self.unproject_op(params, x)


class Spec(NamedTuple):
    """A model's math-relevant fields (see ``Model``)."""

    name: str
    focal: int
    kind: str
    distortion: Distortion | None
    camera_map: CameraMap | None


def _solved(spec: Spec, params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The unprojection through its op (``unproject_<model>``), so that the derivatives of anything
    built on it are the IFT's. Where the C++ kernel runs, through it: tracing (torch.compile, the
    AOT dispatch of ``torch.library.opcheck``) sees one opaque op, not Newton's steps unrolled
    (24 of them, minutes to trace through two orders of autograd). On the torch path its Function;
    inside torch.compile (which cannot trace a Function within a Function's backward) the value
    itself, first order only there. Compiling, only names and tensors are touched: Dynamo cannot
    wrap the ``Op`` object inside a Function's backward ("SourcelessBuilder.create does not know
    how to wrap")."""
    name = f"unproject_{spec.name.lower()}"
    if torch.compiler.is_compiling():
        if _backend.runs_on_cpp(name, (params, x), spec.name in CPP_MODELS):
            return _cpp.raw(name)(params, x)
        return _unproject_value(spec, params, x)
    op = REGISTRY[name]
    if op.runs_on_cpp((params, x)):
        return op.cpp_function.apply(params, x)  # type: ignore[union-attr]
    return op.function.apply(params, x)


def _normalized(spec: Spec, k: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, ...]:
    if spec.camera_map is not None:
        return spec.camera_map(k, X)
    valid = X[..., 2] >= _eps()
    u, J = _pinhole_plane(X)
    if spec.kind == "fisheye":
        u, J_fisheye = _fisheye_plane(u)
        J = J_fisheye @ J
    if spec.distortion is None:
        return u, J, u.new_zeros(*u.shape, 0), valid
    m, J_u, J_k = spec.distortion(k, u)
    return m, J_u @ J, J_k, valid


def _split(spec: Spec, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(f (*, 2), c (*, 2), k (*, K))``: focal lengths (one repeated), principal point, extras."""
    if spec.focal == 0:
        return params.new_ones(*params.shape[:-1], 2), params.new_zeros(*params.shape[:-1], 2), params
    f = params[..., :1].expand(*params.shape[:-1], 2) if spec.focal == 1 else params[..., :2]
    return f, params[..., spec.focal : spec.focal + 2], params[..., spec.focal + 2 :]


def _project_jacobians(
    spec: Spec, params: torch.Tensor, X: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(x (*, 2), J_params (*, 2, P), J_X (*, 2, 3))`` on the torch path (no validation)."""
    batch = torch.broadcast_shapes(params.shape[:-1], X.shape[:-1])
    params, X = params.expand(*batch, params.shape[-1]), X.expand(*batch, 3)
    f, c, k = _split(spec, params)
    m, J_X, J_k, valid = _normalized(spec, k, X)
    x = f * m + c
    if spec.focal == 0:
        J_params = J_k
    else:
        J_f = m.unsqueeze(-1) if spec.focal == 1 else torch.diag_embed(m)
        J_params = torch.cat([J_f, _eye2(m), f.unsqueeze(-1) * J_k], -1)
    J_X = f.unsqueeze(-1) * J_X
    nan = torch.tensor(math.nan, dtype=x.dtype, device=x.device)
    invalid = ~valid
    zero_params, zero_X = _structural_zeros(spec, params.shape[-1], x.device)
    # nan where COLMAP has no projection, but a structural zero stays 0 for every input (the
    # library's contract; f nan times a 0 entry would make it nan)
    return (
        torch.where(invalid.unsqueeze(-1), nan, x),
        torch.where(zero_params, 0.0, torch.where(invalid[..., None, None], nan, J_params)),
        torch.where(zero_X, 0.0, torch.where(invalid[..., None, None], nan, J_X)),
    )


def _structural_zeros(spec: Spec, P: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(J_params (2, P), J_X (2, 3))`` bool: the entries that are 0 for every input (csrc/imgeom_cameras.h
    names the same): the other focal length and principal-point coordinate of a row, the thin
    prisms' other row, for a pinhole plane without distortion x's Y and y's X, and equirectangular's
    other image size and x's Y."""
    zero_params = torch.zeros(2, P, dtype=torch.bool, device=device)
    zero_X = torch.zeros(2, 3, dtype=torch.bool, device=device)
    F = spec.focal
    if F:
        zero_params[0, F + 1] = zero_params[1, F] = True
    if F == 2:
        zero_params[0, 1] = zero_params[1, 0] = True
    if spec.distortion is _thin_prism_fisheye_distortion:
        zero_params[1, F + 2 + 6] = zero_params[0, F + 2 + 7] = True
    if spec.distortion is _rad_tan_thin_prism_distortion:
        zero_params[1, F + 2 + 8] = zero_params[1, F + 2 + 9] = True
        zero_params[0, F + 2 + 10] = zero_params[0, F + 2 + 11] = True
    if spec.kind == "pinhole" and spec.distortion is None:
        zero_X[0, 1] = zero_X[1, 0] = True
    if spec.name == "EQUIRECTANGULAR":  # x on (w, X, Z) only, y on h
        zero_params[0, 1] = zero_params[1, 0] = zero_X[0, 1] = True
    return zero_params, zero_X


def _unproject_value(spec: Spec, params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The z = 1 point ``(u, v, 1)`` that projects to ``x`` (nan where there is none)."""
    batch = torch.broadcast_shapes(params.shape[:-1], x.shape[:-1])
    params, x = params.expand(*batch, params.shape[-1]), x.expand(*batch, 2)
    f, c, k = _split(spec, params)
    ud = (x - c) / f
    one = torch.ones_like(ud[..., :1])
    if spec.name == "EQUIRECTANGULAR":
        ray = _equirectangular_ray(params, x)
        z = ray[..., 2:]
        ok = z > _eps()
        uv = ray[..., :2] / torch.where(ok, z, one)
        return torch.where(ok, torch.cat([uv, one], -1), math.nan)
    if spec.name in ("SIMPLE_DIVISION", "DIVISION"):
        uv = ud / (1.0 + k * (ud * ud).sum(-1, keepdim=True))
        return torch.cat([uv, one], -1)
    if spec.name == "EUCM":
        return _eucm_unproject(k, ud)
    if spec.distortion is None:
        uv = _normal_from_fisheye(ud) if spec.kind == "fisheye" else ud
        return torch.cat([uv, one], -1)
    plane, converged = _undistort(spec.distortion, k, ud)
    uv = _normal_from_fisheye(plane) if spec.kind == "fisheye" else plane
    return torch.where(converged.unsqueeze(-1), torch.cat([uv, one], -1), math.nan)


def _unproject_jacobians(
    spec: Spec, params: torch.Tensor, x: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(U (*, 3), J_params (*, 3, P), J_x (*, 3, 2))`` by the implicit function theorem at the
    solution (the z row is 0). U comes from the op: the Jacobians' own derivatives are the
    implicit function theorem's too."""
    U = _solved(spec, params, x)
    return (U, *_inverse_jacobians(spec, params, U))


def _inverse_jacobians(spec: Spec, params: torch.Tensor, U: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``-J_u^-1 J_p`` and ``J_u^-1`` at the solution U, padded with the z row (zeros)."""
    _, J_p, J_X = _project_jacobians(spec, params, U)
    J_u = J_X[..., :2]
    a, b, c, d = J_u[..., 0, 0], J_u[..., 0, 1], J_u[..., 1, 0], J_u[..., 1, 1]
    inverse = torch.stack([torch.stack([d, -b], -1), torch.stack([-c, a], -1)], -2) / (a * d - b * c)[..., None, None]
    # the projection's structural zeros carry over (an off-diagonal 0 of J_u is one of its inverse;
    # an entry of inverse @ J_p whose every product has a structural 0 factor is one): kept 0 for
    # every input, as the projection's, where a nan or inf elsewhere would spread through the solve
    zero_p, zero_X = _structural_zeros(spec, J_p.shape[-1], J_p.device)
    zero_inverse = torch.zeros(2, 2, dtype=torch.bool, device=J_p.device)
    zero_inverse[0, 1], zero_inverse[1, 0] = zero_X[0, 1], zero_X[1, 0]
    zero_solved = (zero_inverse[:, :, None] | zero_p[None, :, :]).all(1)
    inverse = torch.where(zero_inverse, 0.0, inverse)
    zero_row = torch.zeros_like(inverse[..., :1, :])
    J_x = torch.cat([inverse, zero_row], -2)
    J_params = torch.cat([torch.where(zero_solved, 0.0, -(inverse @ J_p)), torch.zeros_like(J_p[..., :1, :])], -2)
    return J_params, J_x


def _solve2(J: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``J^-1 b`` for 2x2 ``J (*, 2, 2)``, ``b (*, 2)`` (Cramer's rule: differentiable, batched)."""
    a, c, d, e = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    det = a * e - c * d
    return torch.stack([e * b[..., 0] - c * b[..., 1], a * b[..., 1] - d * b[..., 0]], -1) / det.unsqueeze(-1)


def _unproject_reference(model: Model, params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The unprojection for the tests, independent of the implicit function theorem: a closed form
    differentiated by autograd, or autograd through three Newton steps on the distortion from the
    op's solution (detached). Unrolled Newton's derivatives at its fixed point are exact to the order
    of the steps: three, the third derivatives the tests take."""
    if model.distortion is None:
        return model.unproject_value(params, x)
    # the start: the op's solution, detached (its Function solves once, beneath any transform)
    uv = model.unproject_op(params, x)[..., :2].detach()
    plane = _fisheye_plane(uv)[0] if model.kind == "fisheye" else uv
    f, c, k = _split(model.spec, params)
    target = (x - c) / f
    for _ in range(3):
        m, J, _ = model.distortion(k, plane)
        plane = plane - _solve2(J, m - target)
    uv = _normal_from_fisheye(plane) if model.kind == "fisheye" else plane
    return torch.cat([uv, torch.ones_like(uv[..., :1])], -1)


def _undistort(distortion: Distortion, k: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``distortion(k, x) = target`` for x by Newton's method from ``x = target`` (FOV: from
    its closed-form inverse, ``_NEWTON_STARTS``), each step
    clipped to ``max(0.1 |x|, 0.1)`` (COLMAP's trust region), to machine precision: ``(x,
    converged)``. Up to 100 steps (COLMAP's), checked for convergence every 4; inside
    torch.compile or a torch.func transform (no data-dependent control flow there) 24 steps,
    enough from the distorted point for the sample ranges (5 to 8 measured); the same where it
    is traced on fake tensors (``torch.library.opcheck``)."""
    x = _newton_start(distortion, k, target)
    tol = 4 * torch.finfo(target.dtype).eps
    converged = torch.zeros(target.shape[:-1], dtype=torch.bool, device=target.device)
    tracing = traced(target)
    for iteration in range(24 if tracing else 100):
        m, J, _ = distortion(k, x)
        step = _solve2(J, m - target)
        # The clip factor is a constant to derivatives (it is 1 near the solution, where the
        # derivatives of the iterations converge; the norm of a step 0 has none).
        with torch.no_grad():
            radius = torch.clamp(0.1 * torch.linalg.vector_norm(x, dim=-1, keepdim=True), min=0.1)
            norm = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
            clip = radius / torch.where(norm > radius, norm, radius)
        step = step * clip
        x = torch.where(converged.unsqueeze(-1), x, x - step)
        with torch.no_grad():
            size = torch.linalg.vector_norm(step, dim=-1)
            converged = converged | (size <= tol * (torch.linalg.vector_norm(x, dim=-1) + 1))
        if not tracing and iteration % 4 == 3 and bool(converged.all()):
            break
    return x, converged


def _eucm_unproject(k: torch.Tensor, ud: torch.Tensor) -> torch.Tensor:
    """EUCM's closed-form inverse (COLMAP's ``CamFromImg``), nan where it fails."""
    alpha, beta = k[..., :1], k[..., 1:2]
    r2 = (ud * ud).sum(-1, keepdim=True)
    gamma = 1 - alpha
    radicand = 1 - (alpha - gamma) * beta * r2
    root = torch.sqrt(torch.where(radicand >= 0, radicand, torch.ones_like(radicand)))
    helper_den = alpha * root + gamma
    helper = (1 - alpha * alpha * beta * r2) / helper_den
    ok = (radicand >= 0) & (helper_den >= _eps()) & (helper >= _eps())
    uv = ud / torch.where(ok, helper, torch.ones_like(helper))
    return torch.where(ok, torch.cat([uv, torch.ones_like(r2)], -1), math.nan)


def _equirectangular_ray(params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``(cos phi sin theta, -sin phi, cos phi cos theta)``, ``theta = 2 pi (x / W - 1/2)``,
    ``phi = pi (1/2 - y / H)``."""
    theta = 2 * math.pi * (x[..., :1] / params[..., :1] - 0.5)
    phi = math.pi * (0.5 - x[..., 1:] / params[..., 1:2])
    return torch.cat([torch.cos(phi) * torch.sin(theta), -torch.sin(phi), torch.cos(phi) * torch.cos(theta)], -1)


# --- the 18 models ----------------------------------------------------------------------

_PINHOLE_FOCAL = {"f": (400.0, 700.0), "fx": (400.0, 700.0), "fy": (400.0, 700.0)}
_FISHEYE_FOCAL = {"f": (330.0, 500.0), "fx": (330.0, 500.0), "fy": (330.0, 500.0)}
_CENTER = {"cx": (300.0, 340.0), "cy": (220.0, 260.0)}


def _ranges(focal: dict[str, tuple[float, float]], **extra: tuple[float, float]) -> dict[str, tuple[float, float]]:
    return {**focal, **_CENTER, **extra}


def _symmetric(**bounds: float) -> dict[str, tuple[float, float]]:
    return {name: (-b, b) for name, b in bounds.items()}


MODELS: dict[str, Model] = {}


#: The models whose ops run the whole transform matrix: one per code path (a distortion of the
#: pinhole plane, of the fisheye plane, a custom map, one without focal lengths); the others share
#: that code and run its core (``Op.matrix``).
FULL_MATRIX = ("OPENCV", "OPENCV_FISHEYE", "EUCM", "EQUIRECTANGULAR")
#: The models whose projection and unprojection have C++ kernels (csrc/imgeom_camera_ops.h,
#: IMGEOM_CAMERA_OPS): all 18. The projections run in lanes (FOV's one element at a time); the
#: unprojections (Newton and the IFT, csrc/imgeom_unprojections.h) one element at a time.
CPP_MODELS = (
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "THIN_PRISM_FISHEYE",
    "RAD_TAN_THIN_PRISM_FISHEYE",
    "SIMPLE_FISHEYE",
    "FISHEYE",
    "FOV",
    "SIMPLE_DIVISION",
    "DIVISION",
    "EUCM",
    "EQUIRECTANGULAR",
)


def _declare(model: Model) -> Model:
    """Register the model and its two ops (``project_<name>``, ``unproject_<name>``)."""
    lower = model.name.lower()
    matrix = "full" if model.name in FULL_MATRIX else "core"
    spec = model.spec
    P = model.num_params
    params_doc = ", ".join(model.params)
    # (lambdas, not bound methods: Dynamo traces a closure's call, not a method object in a Function)
    project_op = Op(
        name=f"project_{lower}",
        args=(Arg("params", (P,)), Arg("X", (3,))),
        out=(2,),
        value=lambda params, X: _project_jacobians(spec, params, X)[0],
        vjp=lambda grad, needs, params, X: _project_vjp(spec, grad, needs, params, X),
        jacobians=lambda params, X: _project_jacobians(spec, params, X),
        reference=lambda params, X: _project_jacobians(spec, params, X)[0],
        sample=lambda gen, batches: _sample_project(model, gen, batches),
        edges=_project_edges(model),
        # pixels f m + c: where they are near 0 (the image's left and top edges) f m and c (~320)
        # cancel, so float32 rounding is ~eps * 640 px there: in units of eps (1 + |x|), up to ~320
        # (measured 14 to 172 over the models). FOV's d x / d omega is a difference of terms
        # ~40x larger near its zero at the samples' omega ~ 0.3 (measured 412).
        k32=1024.0 if model.name == "FOV" else 512.0,
        k64=512.0,
        matrix=matrix,
        cpp=model.name in CPP_MODELS,
        jacobians_doc=f"""COLMAP's {model.name} projection (``ImgFromCam``) and its Jacobians.

    Args:
        params: ``({params_doc})``, shape ``(*, {P})``.
        X: points in the camera frame, shape ``(*, 3)``.

    Returns:
        ``(x, J_params, J_X)``: pixels ``x`` of shape ``(*, 2)`` (nan where COLMAP has none),
        ``J_params`` of shape ``(*, 2, {P})`` in the parameters' order, ``J_X`` of shape ``(*, 2, 3)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import cameras, jacobians
        >>> params = cameras.{model.name}.default_params(500.0, 640, 480, dtype=torch.float64)
        >>> x, J_params, J_X = jacobians.project_{lower}(params, torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64))
        >>> x.shape, J_params.shape, J_X.shape
        (torch.Size([2]), torch.Size([2, {P}]), torch.Size([2, 3]))
    """,
    )
    unproject_op = Op(
        name=f"unproject_{lower}",
        args=(Arg("params", (P,)), Arg("x", (2,))),
        out=(3,),
        value=lambda params, x: _unproject_value(spec, params, x),
        vjp=lambda grad, needs, params, x: _unproject_vjp(spec, grad, needs, params, x),
        jacobians=lambda params, x: _unproject_jacobians(spec, params, x),
        reference=lambda params, x: _unproject_reference(model, params, x),
        sample=lambda gen, batches: _sample_unproject(model, gen, batches),
        k32=256.0,
        k64=1024.0,
        matrix=matrix,
        cpp=model.name in CPP_MODELS,
        jacobians_doc=f"""COLMAP's {model.name} unprojection (``CamFromImg``) and its Jacobians (by the IFT).

    Args:
        params: ``({params_doc})``, shape ``(*, {P})``.
        x: pixels, shape ``(*, 2)``.

    Returns:
        ``(U, J_params, J_x)``: the z = 1 point ``U`` of shape ``(*, 3)`` (nan where there is none),
        ``J_params`` of shape ``(*, 3, {P})``, ``J_x`` of shape ``(*, 3, 2)`` (their z rows are 0).

    Example:
        >>> import torch
        >>> from torch_imgeom import cameras, jacobians
        >>> params = cameras.{model.name}.default_params(500.0, 640, 480, dtype=torch.float64)
        >>> U, J_params, J_x = jacobians.unproject_{lower}(params, torch.tensor([320.0, 240.0], dtype=torch.float64))
        >>> U.shape, J_params.shape, J_x.shape
        (torch.Size([3]), torch.Size([3, {P}]), torch.Size([3, 2]))
    """,
    )
    object.__setattr__(model, "project_op", project_op)
    object.__setattr__(model, "unproject_op", unproject_op)
    globals()[project_op.name.upper()] = project_op
    globals()[unproject_op.name.upper()] = unproject_op
    MODELS[model.name] = model
    return model


def _project_vjp(
    spec: Spec, grad: torch.Tensor, needs: Sequence[bool], params: torch.Tensor, X: torch.Tensor
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    _, J_params, J_X = _project_jacobians(spec, params, X)
    g = grad.unsqueeze(-2)
    return (
        (g @ J_params).squeeze(-2) if needs[0] else None,
        (g @ J_X).squeeze(-2) if needs[1] else None,
    )


def _unproject_vjp(
    spec: Spec, grad: torch.Tensor, needs: Sequence[bool], params: torch.Tensor, x: torch.Tensor
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    # The solution through the op's Function: its derivatives (a second order) are the IFT's too.
    J_params, J_x = _inverse_jacobians(spec, params, _solved(spec, params, x))
    g = grad.unsqueeze(-2)
    return (
        (g @ J_params).squeeze(-2) if needs[0] else None,
        (g @ J_x).squeeze(-2) if needs[1] else None,
    )


def _uniform(gen: torch.Generator, shape: Sequence[int], lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(*shape, generator=gen, dtype=torch.float64)


def _sample_params(model: Model, gen: torch.Generator, batch: Sequence[int]) -> torch.Tensor:
    if model.name == "EQUIRECTANGULAR":
        return torch.tensor([640.0, 480.0], dtype=torch.float64).expand(*batch, 2).clone()
    columns = [_uniform(gen, (*batch, 1), *model.sample[name]) for name in model.params]
    return torch.cat(columns, -1)


def _sample_points(model: Model, gen: torch.Generator, batch: Sequence[int]) -> torch.Tensor:
    """Camera points: directions within ~60 degrees of the axis (all of them: equirectangular)."""
    if model.name == "EQUIRECTANGULAR":
        d = torch.randn(*batch, 3, generator=gen, dtype=torch.float64)
        return d * _uniform(gen, (*batch, 1), 1.0, 4.0) / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    uv = _uniform(gen, (*batch, 2), -0.6, 0.6)
    depth = _uniform(gen, (*batch, 1), 1.0, 4.0)
    return torch.cat([uv * depth, depth], -1)


def _sample_project(model: Model, gen: torch.Generator, batches: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    return _sample_params(model, gen, batches[0]), _sample_points(model, gen, batches[1])


def _sample_unproject(
    model: Model, gen: torch.Generator, batches: Sequence[tuple[int, ...]]
) -> tuple[torch.Tensor, ...]:
    """Parameters and the pixels of sampled points (equirectangular: of the front half)."""
    params = _sample_params(model, gen, batches[0])
    X = _sample_points(model, gen, batches[1])
    if model.name == "EQUIRECTANGULAR":
        X = torch.cat([X[..., :2], X[..., 2:].abs() + 0.2], -1)
    # (batches that do not broadcast, for the error tests: the pixels of other parameters)
    imaging = params if tuple(batches[0]) == tuple(batches[1]) else _sample_params(model, gen, batches[1])
    with torch.no_grad():
        x = model.project_value(imaging, X)
    return params, x


def _project_edges(model: Model) -> tuple[Edge, ...]:
    """A point on the axis (every plane's r = 0) and one at 1e-8 of it."""
    gen = torch.Generator().manual_seed(model.model_id)
    params = _sample_params(model, gen, (2,))
    X = torch.tensor([[0.0, 0.0, 2.0], [1e-8, -2e-8, 1.5]], dtype=torch.float64)
    return (Edge("on and near the axis", (params.float().double(), X.float().double()), second_order=False),)


SIMPLE_PINHOLE = _declare(Model("SIMPLE_PINHOLE", 0, ("f", "cx", "cy"), 1, "pinhole", sample=_ranges(_PINHOLE_FOCAL)))
PINHOLE = _declare(Model("PINHOLE", 1, ("fx", "fy", "cx", "cy"), 2, "pinhole", sample=_ranges(_PINHOLE_FOCAL)))
SIMPLE_RADIAL = _declare(
    Model(
        "SIMPLE_RADIAL",
        2,
        ("f", "cx", "cy", "k"),
        1,
        "pinhole",
        _radial_distortion,
        sample=_ranges(_PINHOLE_FOCAL, **_symmetric(k=0.1)),
    )
)
RADIAL = _declare(
    Model(
        "RADIAL",
        3,
        ("f", "cx", "cy", "k1", "k2"),
        1,
        "pinhole",
        _radial_distortion,
        sample=_ranges(_PINHOLE_FOCAL, **_symmetric(k1=0.1, k2=0.02)),
    )
)
OPENCV = _declare(
    Model(
        "OPENCV",
        4,
        ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
        2,
        "pinhole",
        _opencv_distortion,
        sample=_ranges(_PINHOLE_FOCAL, **_symmetric(k1=0.1, k2=0.02, p1=2e-3, p2=2e-3)),
    )
)
OPENCV_FISHEYE = _declare(
    Model(
        "OPENCV_FISHEYE",
        5,
        ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
        2,
        "fisheye",
        _radial_distortion,
        sample=_ranges(_FISHEYE_FOCAL, **_symmetric(k1=0.05, k2=0.01, k3=5e-3, k4=1e-3)),
    )
)
FULL_OPENCV = _declare(
    Model(
        "FULL_OPENCV",
        6,
        ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
        2,
        "pinhole",
        _full_opencv_distortion,
        sample=_ranges(
            _PINHOLE_FOCAL, **_symmetric(k1=0.1, k2=0.02, p1=2e-3, p2=2e-3, k3=0.01, k4=0.05, k5=0.01, k6=5e-3)
        ),
    )
)
FOV = _declare(
    Model(
        "FOV",
        7,
        ("fx", "fy", "cx", "cy", "omega"),
        2,
        "pinhole",
        _fov_distortion,
        sample=_ranges(_PINHOLE_FOCAL, omega=(0.3, 1.0)),
    )
)
SIMPLE_RADIAL_FISHEYE = _declare(
    Model(
        "SIMPLE_RADIAL_FISHEYE",
        8,
        ("f", "cx", "cy", "k"),
        1,
        "fisheye",
        _radial_distortion,
        sample=_ranges(_FISHEYE_FOCAL, **_symmetric(k=0.05)),
    )
)
RADIAL_FISHEYE = _declare(
    Model(
        "RADIAL_FISHEYE",
        9,
        ("f", "cx", "cy", "k1", "k2"),
        1,
        "fisheye",
        _radial_distortion,
        sample=_ranges(_FISHEYE_FOCAL, **_symmetric(k1=0.05, k2=0.01)),
    )
)
THIN_PRISM_FISHEYE = _declare(
    Model(
        "THIN_PRISM_FISHEYE",
        10,
        ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1"),
        2,
        "fisheye",
        _thin_prism_fisheye_distortion,
        sample=_ranges(
            _FISHEYE_FOCAL, **_symmetric(k1=0.05, k2=0.01, p1=1e-3, p2=1e-3, k3=5e-3, k4=1e-3, sx1=1e-3, sy1=1e-3)
        ),
    )
)
RAD_TAN_THIN_PRISM_FISHEYE = _declare(
    Model(
        "RAD_TAN_THIN_PRISM_FISHEYE",
        11,
        ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0", "s1", "s2", "s3"),
        2,
        "fisheye",
        _rad_tan_thin_prism_distortion,
        sample=_ranges(
            _FISHEYE_FOCAL,
            **_symmetric(
                k0=0.05,
                k1=0.01,
                k2=5e-3,
                k3=1e-3,
                k4=5e-4,
                k5=1e-4,
                p0=1e-3,
                p1=1e-3,
                s0=1e-3,
                s1=1e-3,
                s2=1e-3,
                s3=1e-3,
            ),
        ),
    )
)
SIMPLE_DIVISION = _declare(
    Model(
        "SIMPLE_DIVISION",
        12,
        ("f", "cx", "cy", "k"),
        1,
        "custom",
        camera_map=_division_map,
        sample=_ranges(_PINHOLE_FOCAL, **_symmetric(k=0.2)),
    )
)
DIVISION = _declare(
    Model(
        "DIVISION",
        13,
        ("fx", "fy", "cx", "cy", "k"),
        2,
        "custom",
        camera_map=_division_map,
        sample=_ranges(_PINHOLE_FOCAL, **_symmetric(k=0.2)),
    )
)
SIMPLE_FISHEYE = _declare(Model("SIMPLE_FISHEYE", 14, ("f", "cx", "cy"), 1, "fisheye", sample=_ranges(_FISHEYE_FOCAL)))
FISHEYE = _declare(Model("FISHEYE", 15, ("fx", "fy", "cx", "cy"), 2, "fisheye", sample=_ranges(_FISHEYE_FOCAL)))
EUCM = _declare(
    Model(
        "EUCM",
        16,
        ("fx", "fy", "cx", "cy", "alpha", "beta"),
        2,
        "custom",
        camera_map=_eucm_map,
        sample=_ranges({"fx": (350.0, 500.0), "fy": (350.0, 500.0)}, alpha=(0.3, 0.7), beta=(0.8, 1.2)),
    )
)
EQUIRECTANGULAR = _declare(Model("EQUIRECTANGULAR", 17, ("w", "h"), 0, "custom", camera_map=_equirectangular_map))


def model(name: str) -> Model:
    """The model called ``name`` (COLMAP's spelling); a ValueError naming the 18 otherwise."""
    if name not in MODELS:
        raise ValueError(f"unknown camera model {name!r}; COLMAP's models are {', '.join(MODELS)}")
    return MODELS[name]
