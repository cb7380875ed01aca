"""The Levenberg-Marquardt trust-region strategy (Ceres's ``levenberg_marquardt_strategy.cc``).

It owns, per problem of a batch, the trust-region radius and the decrease factor:

- the damping of a step: ``D^2 = clamp(diag(J^T J), min_diagonal, max_diagonal) / radius``, so
  that the step solves ``(J^T J + D^2) dx = -J^T r``;
- ``step_accepted(q)``: ``radius /= max(1/3, 1 - (2q - 1)^3)`` (Nielsen), capped at
  ``max_trust_region_radius``, and the decrease factor back to 2;
- ``step_rejected()``: ``radius /= decrease_factor``, ``decrease_factor *= 2``.
"""

from __future__ import annotations

import torch

from .options import SolverOptions


class LevenbergMarquardtStrategy:
    """Radius and decrease factor of ``shape`` problems (``()`` for one problem)."""

    def __init__(
        self, shape: tuple[int, ...], options: SolverOptions, dtype: torch.dtype, device: torch.device
    ) -> None:
        self.options = options
        self.radius = torch.full(shape, float(options.initial_trust_region_radius), dtype=dtype, device=device)
        self.decrease_factor = torch.full(shape, 2.0, dtype=dtype, device=device)

    def damping(self, diagonal: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """``D^2`` from ``diag(J^T J)`` (``(*, P)``) for the problems ``index`` (all when None)."""
        radius = self.radius if index is None else self.radius[index]
        clamped = diagonal.clamp(self.options.min_diagonal, self.options.max_diagonal)
        return clamped / radius.unsqueeze(-1) if radius.dim() else clamped / radius

    def step_accepted(self, quality: torch.Tensor | float, index: torch.Tensor | None = None) -> None:
        """Ceres's ``StepAccepted``: grow the radius by the step quality (relative decrease)."""
        ones = torch.ones_like(self.radius if index is None else self.radius[index], dtype=torch.bool)
        self.update(ones, torch.as_tensor(quality, dtype=self.radius.dtype, device=self.radius.device), index)

    def step_rejected(self, index: torch.Tensor | None = None) -> None:
        """Ceres's ``StepRejected``: shrink the radius, double the decrease factor."""
        zeros = torch.zeros_like(self.radius if index is None else self.radius[index], dtype=torch.bool)
        self.update(zeros, torch.zeros((), dtype=self.radius.dtype, device=self.radius.device), index)

    def update(self, accepted: torch.Tensor, quality: torch.Tensor, index: torch.Tensor | None = None) -> None:
        """``step_accepted(quality)`` where ``accepted``, ``step_rejected()`` elsewhere, at once
        for a batch of problems."""
        radius = self.radius if index is None else self.radius[index]
        factor = self.decrease_factor if index is None else self.decrease_factor[index]
        grown = radius / torch.clamp(1.0 - (2.0 * quality - 1.0) ** 3, min=1.0 / 3.0)
        new_radius = torch.where(accepted, grown.clamp(max=self.options.max_trust_region_radius), radius / factor)
        new_factor = torch.where(accepted, torch.full_like(factor, 2.0), 2.0 * factor)
        if index is None:
            self.radius, self.decrease_factor = new_radius, new_factor
        else:
            self.radius[index] = new_radius
            self.decrease_factor[index] = new_factor

    def radius_too_small(self, index: torch.Tensor | None = None) -> torch.Tensor:
        """Where the radius has fallen to ``min_trust_region_radius``."""
        radius = self.radius if index is None else self.radius[index]
        return radius <= self.options.min_trust_region_radius
