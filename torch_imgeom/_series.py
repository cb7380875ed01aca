"""Scalar functions of an angle that cancel catastrophically near zero.

Every function here takes the *square* of its argument (``theta_sq``): they are all even,
so a Taylor series in ``theta_sq`` is a polynomial, smooth at 0 for autograd (double
backward) with no ``sqrt`` at the origin.

Below ``SERIES_BELOW`` (on the angle) the truncated Taylor series is used; above it the
closed form. Both branches are accurate to a few ulps of the dtype at the switch: the
closed forms of ``sinc_deriv_over_x`` and friends lose about ``3 eps / theta^2``
relative to cancellation, i.e. a few ulps at theta = 1, and the series are cut where the
first omitted term is below ``eps / 10`` at theta = 1. This table is the one place that
decides it; the C++ kernels read the same numbers from ``csrc/imgeom_math.h``.
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from math import factorial

import torch

#: Angle below which the Taylor branch is taken (same for every dtype: it is where the
#: closed forms lose at most ~3 ulps).
SERIES_BELOW = 1.0

#: Number of Taylor terms per dtype: the first omitted term at theta = 1 is < eps / 10.
SERIES_TERMS: dict[torch.dtype, int] = {
    torch.float64: 9,
    torch.float32: 6,
    torch.float16: 4,
    torch.bfloat16: 4,
}


def _coefficients(term: Callable[[int], Fraction]) -> list[float]:
    return [float(term(j)) for j in range(max(SERIES_TERMS.values()))]


# Coefficients c_j of sum_j c_j * theta_sq**j, derived exactly from the sin/cos series.
_SINC = _coefficients(lambda j: Fraction((-1) ** j, factorial(2 * j + 1)))
# sinc'(x) / x = (x cos x - sin x) / x^3
_SINC_DERIV_OVER_X = _coefficients(lambda j: Fraction((-1) ** (j + 1) * 2 * (j + 1), factorial(2 * j + 3)))
# (1 - cos x) / x^2
_ONE_MINUS_COS_OVER_SQ = _coefficients(lambda j: Fraction((-1) ** j, factorial(2 * j + 2)))
# d/dx [(1 - cos x) / x^2] / x = (x sin x - 2 (1 - cos x)) / x^4
_ONE_MINUS_COS_DERIV_OVER_X = _coefficients(lambda j: Fraction((-1) ** (j + 1) * 2 * (j + 1), factorial(2 * j + 4)))
# (x - sin x) / x^3
_X_MINUS_SIN_OVER_CUBE = _coefficients(lambda j: Fraction((-1) ** j, factorial(2 * j + 3)))


ClosedForm = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _terms(dtype: torch.dtype) -> int:
    return SERIES_TERMS.get(dtype, SERIES_TERMS[torch.float64])


def _horner(s: torch.Tensor, coefficients: list[float]) -> torch.Tensor:
    out = torch.full_like(s, coefficients[-1])
    for c in reversed(coefficients[:-1]):
        out = out * s + c
    return out


def _even_function(
    theta_sq: torch.Tensor, coefficients: list[float], closed_form: ClosedForm, theta: torch.Tensor | None = None
) -> torch.Tensor:
    """Series below the switch, closed form above; the unused branch never sees 0.

    ``theta`` may be given where the caller has the angle itself (so that huge angles
    whose square overflows still get the closed form right).
    """
    small = theta_sq < SERIES_BELOW * SERIES_BELOW
    one = torch.ones_like(theta_sq)
    safe_sq = torch.where(small, one, theta_sq)
    safe = torch.sqrt(safe_sq) if theta is None else torch.where(small, one, theta)
    series = _horner(theta_sq, coefficients[: _terms(theta_sq.dtype)])
    return torch.where(small, series, closed_form(safe_sq, safe))


def sinc_sq_arg(theta_sq: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
    """sin(x) / x as a function of x**2 (``theta`` = x where the caller has it)."""
    return _even_function(theta_sq, _SINC, lambda s, x: torch.sin(x) / x, theta)


def sinc_deriv_over_x(theta_sq: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
    """sinc'(x) / x = (x cos x - sin x) / x**3, as a function of x**2; -1/3 at 0."""
    return _even_function(theta_sq, _SINC_DERIV_OVER_X, lambda s, x: (torch.cos(x) - torch.sin(x) / x) / (x * x), theta)


def one_minus_cos_over_sq(theta_sq: torch.Tensor) -> torch.Tensor:
    """(1 - cos x) / x**2 = sinc(x/2)**2 / 2, exact and cancellation-free for every x."""
    half_sinc = sinc_sq_arg(theta_sq * 0.25)
    return 0.5 * half_sinc * half_sinc


def one_minus_cos_deriv_over_x(theta_sq: torch.Tensor) -> torch.Tensor:
    """d/dx[(1 - cos x) / x**2] / x = (x sin x - 2 (1 - cos x)) / x**4; -1/12 at 0."""

    def closed(s: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        half = torch.sin(0.5 * x)
        return (torch.sin(x) / x - 4.0 * half * half / s) / s

    return _even_function(theta_sq, _ONE_MINUS_COS_DERIV_OVER_X, closed)


def x_minus_sin_over_cube(theta_sq: torch.Tensor) -> torch.Tensor:
    """(x - sin x) / x**3 as a function of x**2; 1/6 at 0."""
    return _even_function(theta_sq, _X_MINUS_SIN_OVER_CUBE, lambda s, x: (1.0 - torch.sin(x) / x) / s)


# atan(sqrt(t)) / sqrt(t): the closed form has no cancellation; only its smoothness at
# t = 0 needs the series, so the switch is far lower (first omitted term t^5 / 11).
ATAN_SERIES_BELOW = 1e-4
_ATAN_RATIO = [1.0, -1.0 / 3.0, 1.0 / 5.0, -1.0 / 7.0, 1.0 / 9.0]


def atan_sqrt_ratio(t: torch.Tensor) -> torch.Tensor:
    """atan(sqrt(t)) / sqrt(t) for t >= 0; 1 at 0, smooth in t."""
    small = t < ATAN_SERIES_BELOW
    safe = torch.sqrt(torch.where(small, torch.ones_like(t), t))
    return torch.where(small, _horner(t, _ATAN_RATIO), torch.atan(safe) / safe)
