"""Scalar functions of an angle that cancel catastrophically near zero: the one table.

Every function here is even, so it is a function of the *square* of its argument
(``theta_sq``); its Taylor series in ``theta_sq`` is a polynomial, smooth at 0 to every
order, with no ``sqrt`` at the origin. Below ``SERIES_BELOW`` (on the angle) the truncated
series is used, above it the closed form. Both are accurate to a few ulps at the switch:
the closed forms lose about ``3 eps / theta^2`` to cancellation (a few ulps at theta = 1),
and the series are cut where the first omitted term is below ``eps / 10`` at theta = 1.

This table is the single source of the thresholds, term counts and coefficients:

- the Python functions below are *generated* from it with the coefficients as literals
  (Dynamo treats global Python floats as graph inputs under ``dynamic=True`` and then fails
  inside autograd.Function subgraphs; literals are constants);
- ``python -m torch_imgeom._series`` prints ``csrc/imgeom_series.h``, the C++ twin, which
  ``setup.py`` regenerates before compiling and ``tests/test_contracts.py`` checks for drift.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from math import factorial

import torch

#: Angle below which the Taylor branch is taken, for every dtype.
SERIES_BELOW = 1.0

#: Taylor terms per dtype: the first omitted term at theta = 1 is below eps / 10.
SERIES_TERMS: dict[torch.dtype, int] = {
    torch.float64: 9,
    torch.float32: 6,
    torch.float16: 4,
    torch.bfloat16: 4,
}

#: atan(sqrt(t)) / sqrt(t): its closed form has no cancellation, only its smoothness at
#: t = 0 needs the series, so the switch is far lower (first omitted term t^5 / 11).
ATAN_SERIES_BELOW = 1e-4
ATAN_TERMS = 5


@dataclass(frozen=True)
class EvenFunction:
    """An even function f(x) = sum_j c_j x^(2j), written as a function of s = x^2.

    Attributes:
        name: Python and C++ name of ``f`` as a function of ``s`` (``*_sq_arg`` style).
        coefficient: exact ``c_j``.
        closed: the closed form as a Python expression in ``s`` (= x^2 >= 1) and ``x``.
        doc: one line.
    """

    name: str
    coefficient: Callable[[int], Fraction]
    closed: str
    doc: str

    def coefficients(self, terms: int) -> list[float]:
        return [float(self.coefficient(j)) for j in range(terms)]


FUNCTIONS: tuple[EvenFunction, ...] = (
    EvenFunction(
        "cos_sq_arg",
        lambda j: Fraction((-1) ** j, factorial(2 * j)),
        "torch.cos(x)",
        "cos(x) as a function of s = x^2, smooth at 0 (no sqrt there); 1 at 0.",
    ),
    EvenFunction(
        "sinc_sq_arg",
        lambda j: Fraction((-1) ** j, factorial(2 * j + 1)),
        "torch.sin(x) / x",
        "sin(x) / x as a function of s = x^2; 1 at 0.",
    ),
    EvenFunction(
        "sinc_deriv_over_x",
        lambda j: Fraction((-1) ** (j + 1) * 2 * (j + 1), factorial(2 * j + 3)),
        "(torch.cos(x) - torch.sin(x) / x) / s",
        "sinc'(x) / x = (x cos x - sin x) / x^3 as a function of s = x^2; -1/3 at 0.",
    ),
    EvenFunction(
        "one_minus_cos_deriv_over_x",
        lambda j: Fraction((-1) ** (j + 1) * 2 * (j + 1), factorial(2 * j + 4)),
        "(torch.sin(x) / x - 4.0 * torch.sin(0.5 * x) ** 2 / s) / s",
        "d/dx[(1 - cos x) / x^2] / x = (x sin x - 2 (1 - cos x)) / x^4 of s = x^2; -1/12 at 0.",
    ),
    EvenFunction(
        "x_minus_sin_over_cube",
        lambda j: Fraction((-1) ** j, factorial(2 * j + 3)),
        "(1.0 - torch.sin(x) / x) / s",
        "(x - sin x) / x^3 as a function of s = x^2; 1/6 at 0.",
    ),
)

_ATAN_RATIO = EvenFunction("atan_sqrt_ratio", lambda j: Fraction((-1) ** j, 2 * j + 1), "", "")


def _horner_source(coefficients: list[float], var: str = "s") -> str:
    """``((c_n s + c_{n-1}) s + ...) s + c_0`` with the coefficients as exact literals."""
    expr = repr(coefficients[-1])
    for c in reversed(coefficients[:-1]):
        expr = f"({expr}) * {var} + {c!r}"
    return expr


def _series_by_dtype_source(fn: EvenFunction, var: str, indent: str) -> str:
    """``if dtype ...: series = <horner>`` for each term count of SERIES_TERMS."""
    by_terms: dict[int, list[torch.dtype]] = {}
    for dtype, terms in SERIES_TERMS.items():
        by_terms.setdefault(terms, []).append(dtype)
    lines: list[str] = []
    default = SERIES_TERMS[torch.float64]
    for terms, dtypes in sorted(by_terms.items()):
        if terms == default:
            continue
        names = ", ".join(f"torch.{str(d).removeprefix('torch.')}" for d in dtypes)
        keyword = "if" if not lines else "elif"
        lines.append(f"{indent}{keyword} {var}.dtype in ({names},):")
        lines.append(f"{indent}    series = {_horner_source(fn.coefficients(terms), var)}")
    body = f"series = {_horner_source(fn.coefficients(default), var)}"
    if lines:
        lines.append(f"{indent}else:")
        lines.append(f"{indent}    {body}")
    else:
        lines.append(f"{indent}{body}")
    return "\n".join(lines)


def _python_source() -> str:
    below_sq = SERIES_BELOW * SERIES_BELOW
    out = []
    for fn in FUNCTIONS:
        out.append(
            f'''
def {fn.name}(theta_sq: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
    """{fn.doc} ``theta``: the angle itself, where the caller has it."""
    small = theta_sq < {below_sq!r}
    one = torch.ones_like(theta_sq)
    s = torch.where(small, one, theta_sq)  # the closed form never sees the series' inputs
    x = torch.sqrt(s) if theta is None else torch.where(small, one, theta)
{_series_by_dtype_source(fn, "theta_sq", "    ")}
    return torch.where(small, series, {fn.closed})
'''
        )
    atan = _horner_source(_ATAN_RATIO.coefficients(ATAN_TERMS), "t")
    out.append(
        f'''
def atan_sqrt_ratio(t: torch.Tensor) -> torch.Tensor:
    """atan(sqrt(t)) / sqrt(t) for t >= 0; 1 at 0, smooth in t."""
    small = t < {ATAN_SERIES_BELOW!r}
    r = torch.sqrt(torch.where(small, torch.ones_like(t), t))
    return torch.where(small, {atan}, torch.atan(r) / r)
'''
    )
    return "".join(out)


# The generated functions: cos_sq_arg, sinc_sq_arg, sinc_deriv_over_x, one_minus_cos_deriv_over_x,
# x_minus_sin_over_cube, atan_sqrt_ratio (see _python_source for their text).
_namespace: dict[str, object] = {"torch": torch}
exec(compile(_python_source(), "<torch_imgeom._series generated>", "exec"), _namespace)
cos_sq_arg: Callable[..., torch.Tensor] = _namespace["cos_sq_arg"]  # type: ignore[assignment]
sinc_sq_arg: Callable[..., torch.Tensor] = _namespace["sinc_sq_arg"]  # type: ignore[assignment]
sinc_deriv_over_x: Callable[..., torch.Tensor] = _namespace["sinc_deriv_over_x"]  # type: ignore[assignment]
one_minus_cos_deriv_over_x: Callable[..., torch.Tensor] = _namespace["one_minus_cos_deriv_over_x"]  # type: ignore[assignment]
x_minus_sin_over_cube: Callable[..., torch.Tensor] = _namespace["x_minus_sin_over_cube"]  # type: ignore[assignment]
atan_sqrt_ratio: Callable[[torch.Tensor], torch.Tensor] = _namespace["atan_sqrt_ratio"]  # type: ignore[assignment]


def one_minus_cos_over_sq(theta_sq: torch.Tensor) -> torch.Tensor:
    """(1 - cos x) / x^2 = sinc(x/2)^2 / 2, exact and cancellation-free for every x."""
    half_sinc = sinc_sq_arg(theta_sq * 0.25)
    return 0.5 * half_sinc * half_sinc


# --- the C++ twin ---------------------------------------------------------------------


def _cpp_array(name: str, values: list[float]) -> str:
    body = ",\n    ".join(repr(v) for v in values)
    return f"constexpr double {name}[{len(values)}] = {{\n    {body}}};\n"


def _cpp_name(fn: EvenFunction) -> str:
    return "k" + "".join(part.title() for part in fn.name.split("_"))


def cpp_header() -> str:
    """The text of ``csrc/imgeom_series.h``: the thresholds, term counts and coefficients."""
    terms = max(SERIES_TERMS.values())
    arrays = "".join(_cpp_array(_cpp_name(fn), fn.coefficients(terms)) for fn in FUNCTIONS)
    arrays += _cpp_array("kAtanSqrtRatio", _ATAN_RATIO.coefficients(ATAN_TERMS))
    return f"""// GENERATED by `python -m torch_imgeom._series` from torch_imgeom/_series.py: do not edit.
// setup.py regenerates it before compiling; tests/test_contracts.py fails when it drifts.
#pragma once

namespace imgeom {{
namespace series {{

constexpr double kBelow = {SERIES_BELOW!r};  // on the angle: series below, closed form above
constexpr double kBelowSq = {SERIES_BELOW * SERIES_BELOW!r};
constexpr double kAtanBelow = {ATAN_SERIES_BELOW!r};  // on t, for atan(sqrt t) / sqrt t
constexpr int kAtanTerms = {ATAN_TERMS};

template <typename T> struct Terms;
template <> struct Terms<double> {{ static constexpr int value = {SERIES_TERMS[torch.float64]}; }};
template <> struct Terms<float> {{ static constexpr int value = {SERIES_TERMS[torch.float32]}; }};

// Coefficients c_j of sum_j c_j s^j, s = x^2, the doubles of the exact fractions.
{arrays}
}}  // namespace series
}}  // namespace imgeom
"""


if __name__ == "__main__":
    sys.stdout.write(cpp_header())
