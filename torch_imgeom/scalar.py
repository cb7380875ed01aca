"""Section 1 of the seed: the unnormalized sinc function and its derivative."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from . import _reference
from ._checks import Arg
from ._op import Edge, Op
from ._series import sinc_deriv_over_x, sinc_sq_arg


def _at_least_1d(fn: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[torch.Tensor], torch.Tensor]:
    """Evaluate ``fn`` on a 1-dim view of a 0-dim input: under nested forward AD a 0-dim tensor
    times a Python float comes out float64 (a PyTorch type-promotion slip)."""

    def wrapped(x: torch.Tensor) -> torch.Tensor:
        return fn(x.reshape(1)).reshape(()) if x.dim() == 0 else fn(x)

    return wrapped


@_at_least_1d
def sinc_value(x: torch.Tensor) -> torch.Tensor:
    """sin(x) / x, 1 at 0."""
    return sinc_sq_arg(x * x, x)


@_at_least_1d
def sinc_derivative(x: torch.Tensor) -> torch.Tensor:
    """sinc'(x) = x (x cos x - sin x) / x^3: the ratio has a series at 0, so no 0/0."""
    return x * sinc_deriv_over_x(x * x, x)


def _sinc_jacobians(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return sinc_value(x), sinc_derivative(x)


def _sinc_vjp(grad: torch.Tensor, _needs: Sequence[bool], x: torch.Tensor) -> tuple[torch.Tensor]:
    return (grad * sinc_derivative(x),)


def _sinc_jvp(tangents: Sequence[torch.Tensor | None], x: torch.Tensor) -> torch.Tensor:
    return tangents[0] * sinc_derivative(x)  # type: ignore[operator]


def _sample_sinc(gen: torch.Generator, b: Sequence[tuple[int, ...]]) -> tuple[torch.Tensor, ...]:
    return (-6.0 + 12.0 * torch.rand(b[0], generator=gen, dtype=torch.float64),)


def _edges_sinc() -> tuple[Edge, ...]:
    x = torch.tensor([0.0, 1e-12, -1e-8, 1e-4, 0.1, 0.999, 1.0, 1.001, math.pi, 2 * math.pi, 1e3])
    gen = torch.Generator().manual_seed(1)
    return (
        Edge("edges", (x.double(),)),
        Edge("random", ((3 * torch.randn(6, generator=gen, dtype=torch.float64)).float().double(),)),
    )


SINC = Op(
    name="sinc",
    args=(Arg("x", ()),),
    out=(),
    value=sinc_value,
    vjp=_sinc_vjp,
    jvp=_sinc_jvp,
    jacobians=_sinc_jacobians,
    reference=_reference.sinc,
    sample=_sample_sinc,
    edges=_edges_sinc(),
    cpp=True,
    elementwise=True,
    jacobians_doc="""Sinc and its derivative ``cos(x)/x - sin(x)/x^2`` (seed eq. 2).

    Args:
        x: radians, shape ``(*)``.

    Returns:
        ``(sinc(x), dsinc/dx)``, both of shape ``(*)``.

    Example:
        >>> import torch
        >>> from torch_imgeom import jacobians
        >>> jacobians.sinc(torch.tensor([1.0]))
        (tensor([0.8415]), tensor([-0.3012]))
    """,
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
    return SINC(x)
