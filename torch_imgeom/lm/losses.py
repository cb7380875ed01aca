"""Robust losses, with Ceres's definitions: ``rho(s)`` of a residual block's squared norm ``s``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

#: The losses both solvers take.
LOSSES = ("trivial", "huber", "cauchy")
#: The losses' codes in the C++ solvers (csrc/refine_kernels.cpp, csrc/ba_minimizer.cpp).
LOSS_CODES = {"trivial": 0, "huber": 1, "cauchy": 2}


@dataclass(frozen=True)
class Loss:
    """A robust loss of squared norms, with scale ``a`` (Ceres's ``HuberLoss(a)``, ``CauchyLoss(a)``).

    - trivial: ``rho(s) = s``;
    - huber: ``s`` for ``s <= a^2``, ``2 a sqrt(s) - a^2`` beyond;
    - cauchy: ``a^2 log(1 + s / a^2)``.

    The cost is ``0.5 * sum rho(s)``. Both robust losses have ``rho'' <= 0``, so Ceres's
    corrector (Triggs et al.) reduces to scaling a block's residuals and Jacobian rows by
    ``sqrt(rho'(s))``: iteratively reweighted least squares, exactly.
    """

    name: str = "trivial"
    scale: float = 1.0

    def check(self, fn: str) -> Loss:
        """Raise a ValueError naming ``fn`` for an unknown loss or a bad scale; return self."""
        if self.name not in LOSSES:
            raise ValueError(f"{fn}: 'loss' must be one of {LOSSES}, got {self.name!r}")
        if isinstance(self.scale, bool) or not isinstance(self.scale, int | float) or not 0 < self.scale < math.inf:
            raise ValueError(f"{fn}: 'loss_scale' must be a positive finite number, got {self.scale!r}")
        return self

    def rho_second(self, s: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        """``rho''(s)`` (the curvature the full Hessian of a robust cost needs): 0 for trivial and
        for Huber inside its threshold, ``-a / (2 s^1.5)`` beyond; ``-1 / (a^2 (1 + s/a^2)^2)`` for Cauchy."""
        a = self.scale if scale is None else scale
        a2 = a * a
        if self.name == "huber":
            inside = s <= a2
            outer = torch.where(inside, a2 * torch.ones_like(s), s)
            return torch.where(inside, torch.zeros_like(s), -0.5 * a / (outer * torch.sqrt(outer)))
        if self.name == "cauchy":
            q = 1.0 + s / a2
            return -1.0 / (a2 * q * q)
        return torch.zeros_like(s)

    def check_range(self, fn: str, dtype: torch.dtype) -> Loss:
        """A robust loss's ``a^2`` must be a normal number of the solve's dtype: a smaller or larger
        scale would underflow to 0 or overflow to inf in ``s / a^2`` (and every problem fail)."""
        if self.trivial:
            return self
        info = torch.finfo(dtype)
        lowest, highest = math.sqrt(info.tiny), math.sqrt(info.max)
        if not lowest <= self.scale <= highest:
            raise ValueError(
                f"{fn}: 'loss_scale' must be within {lowest:.3g}..{highest:.3g} for {dtype} (its square a normal "
                f"number), got {self.scale!r}"
            )
        return self

    @classmethod
    def from_arguments(cls, fn: str, name: str, scale: object) -> tuple[Loss, torch.Tensor | None]:
        """The checked loss of a solver's ``loss`` and ``loss_scale`` arguments, and the scale
        as a tensor when it is one (a 0-dim real floating tensor: the solution is then
        differentiable in it), else None."""
        if isinstance(scale, torch.Tensor):
            if not scale.dtype.is_floating_point:
                raise TypeError(f"{fn}: argument 'loss_scale' must be a number or a floating tensor, got {scale.dtype}")
            if scale.dim() != 0:
                raise ValueError(f"{fn}: argument 'loss_scale' as a tensor must be 0-dim, got {tuple(scale.shape)}")
            return cls(name, float(scale.detach())).check(fn), scale
        return cls(name, scale).check(fn), None  # type: ignore[arg-type]

    @property
    def trivial(self) -> bool:
        return self.name == "trivial"

    def rho(self, s: torch.Tensor, scale: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(rho(s), rho'(s))`` of squared block norms ``s``.

        ``scale``: a 0-dim tensor to use in place of ``self.scale`` (the same value), so that
        the loss is differentiable in its scale; both branches of Huber stay finite under
        autograd (the square root never sees the inner branch's ``s``).
        """
        a = self.scale if scale is None else scale
        a2 = a * a
        if self.name == "huber":
            inside = s <= a2
            root = torch.sqrt(torch.where(inside, a2 * torch.ones_like(s), s))
            rho = torch.where(inside, s, 2.0 * a * root - a2)
            return rho, torch.where(inside, torch.ones_like(s), a / root)
        if self.name == "cauchy":
            return a2 * torch.log1p(s / a2), 1.0 / (1.0 + s / a2)
        return s, torch.ones_like(s)
