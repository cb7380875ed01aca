"""Section 1 of the seed: the unnormalized sinc function and its derivative."""

from __future__ import annotations

import torch

from . import _dispatch
from ._registry import Op, register
from ._series import sinc_deriv_over_x, sinc_sq_arg


def _sinc_value(x: torch.Tensor) -> torch.Tensor:
    return sinc_sq_arg(x * x, x)


def _sinc_derivative(x: torch.Tensor) -> torch.Tensor:
    # sinc'(x) = x * (x cos x - sin x) / x^3: the ratio has a series at 0, so no 0/0.
    return x * sinc_deriv_over_x(x * x, x)


def _sinc_jacobians(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return _sinc_value(x), _sinc_derivative(x)


def _sinc_vjp(grad: torch.Tensor, needs: tuple[bool, ...], x: torch.Tensor) -> tuple[torch.Tensor]:
    return (grad * _sinc_derivative(x),)


def _sinc_jvp(tangents: tuple[torch.Tensor | None, ...], x: torch.Tensor) -> torch.Tensor:
    return tangents[0] * _sinc_derivative(x)


register(
    Op(
        name="sinc",
        args=(("x", ()),),
        value=_sinc_value,
        vjp=_sinc_vjp,
        jvp=_sinc_jvp,
        jacobians=_sinc_jacobians,
        value_dims=0,
        elementwise=True,
    )
)


def sinc(x: torch.Tensor) -> torch.Tensor:
    """Unnormalized sinc, ``sin(x) / x`` with ``sinc(0) = 1`` (seed eq. 1).

    Unlike ``torch.sinc`` (which is ``sin(pi x) / (pi x)``) the argument is in radians as
    is. Near 0 a Taylor series replaces the quotient, so the value and its derivative
    (seed eq. 2, ``cos(x)/x - sin(x)/x^2``, which cancels catastrophically there) are
    accurate for every input.

    Args:
        x: angles in radians, shape ``(*)``.

    Returns:
        ``sin(x) / x``, shape ``(*)``.

    Jacobian:
        Elementwise: ``torch_imgeom.jacobians.sinc(x)`` returns ``(value, dsinc/dx)``, the
        derivative with ``x``'s shape.

    Example:
        >>> import torch, torch_imgeom
        >>> torch_imgeom.sinc(torch.tensor([0.0, torch.pi / 2]))
        tensor([1.0000, 0.6366])
    """
    return _dispatch.apply("sinc", x)
