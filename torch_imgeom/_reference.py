"""Building blocks of the independent plain-autograd references.

Each op declares a ``reference`` (in its topic module) written differently from its
analytic formulas on purpose: matrix exponentials instead of Rodrigues, a quadrature
instead of the sinc series, so that agreement means something. They are used by
``torch_imgeom.verify`` and the tests only, and need nothing but torch.
"""

from __future__ import annotations

import functools
import math

import torch


@functools.cache
def gauss_legendre(n: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Nodes and weights of n-point Gauss-Legendre quadrature on [-1, 1] (Newton on P_n)."""
    nodes, weights = [], []
    for i in range(1, n + 1):
        x = math.cos(math.pi * (i - 0.25) / (n + 0.5))
        for _ in range(100):
            p0, p1 = 1.0, x
            for k in range(2, n + 1):
                p0, p1 = p1, ((2 * k - 1) * x * p1 - (k - 1) * p0) / k
            dp = n * (x * p1 - p0) / (x * x - 1.0)
            step = p1 / dp
            x -= step
            if abs(step) < 1e-16:
                break
        p0, p1 = 1.0, x
        for k in range(2, n + 1):
            p0, p1 = p1, ((2 * k - 1) * x * p1 - (k - 1) * p0) / k
        dp = n * (x * p1 - p0) / (x * x - 1.0)
        nodes.append(x)
        weights.append(2.0 / ((1.0 - x * x) * dp * dp))
    return tuple(nodes), tuple(weights)


def sinc(x: torch.Tensor) -> torch.Tensor:
    """sinc(x) = integral_0^1 cos(x t) dt by 24-point Gauss-Legendre for |x| < 4 (no
    cancellation in it or its derivatives), sin(x)/x beyond (well conditioned there)."""
    nodes, weights = gauss_legendre(24)
    t = torch.tensor([(u + 1) / 2 for u in nodes], dtype=x.dtype, device=x.device)
    w = torch.tensor([v / 2 for v in weights], dtype=x.dtype, device=x.device)
    near = x.abs() < 4
    x_near = torch.where(near, x, torch.zeros_like(x))
    x_far = torch.where(near, torch.full_like(x, 4.0), x)
    quadrature = (torch.cos(x_near.unsqueeze(-1) * t) * w).sum(-1)
    return torch.where(near, quadrature, torch.sin(x_far) / x_far)


def skew(v: torch.Tensor) -> torch.Tensor:
    """[v]_x by stacking rows."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    rows = [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)]
    return torch.stack(rows, -2)


def rotation_matrix(omega: torch.Tensor) -> torch.Tensor:
    """exp([omega]_x) by torch.linalg.matrix_exp."""
    return torch.linalg.matrix_exp(skew(omega))


def matvec(M: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return (M @ x.unsqueeze(-1)).squeeze(-1)


def dehomogenize(h: torch.Tensor) -> torch.Tensor:
    return h[..., :-1] / h[..., -1:]
