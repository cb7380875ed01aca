"""Robust losses, with Ceres's definitions: ``rho(s)`` of a residual block's squared norm ``s``."""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: The losses both solvers take.
LOSSES = ("trivial", "huber", "cauchy")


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
        if isinstance(self.scale, bool) or not isinstance(self.scale, int | float) or not self.scale > 0:
            raise ValueError(f"{fn}: 'loss_scale' must be a positive number, got {self.scale!r}")
        return self

    @property
    def trivial(self) -> bool:
        return self.name == "trivial"

    def rho(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(rho(s), rho'(s))`` of squared block norms ``s``."""
        a2 = self.scale * self.scale
        if self.name == "huber":
            inside = s <= a2
            root = torch.sqrt(torch.where(inside, torch.full_like(s, a2), s))
            rho = torch.where(inside, s, 2.0 * self.scale * root - a2)
            return rho, torch.where(inside, torch.ones_like(s), self.scale / root)
        if self.name == "cauchy":
            return a2 * torch.log1p(s / a2), 1.0 / (1.0 + s / a2)
        return s, torch.ones_like(s)
