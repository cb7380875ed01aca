"""Levenberg-Marquardt in the manner of Ceres Solver: the pieces both solvers share.

- ``status``: why a problem stopped (``Status``), the same codes for the batched solver of
  ``torch_imgeom.refine`` and the bundle adjuster of ``torch_imgeom.ba``;
- ``options``: the tolerances and trust-region settings, Ceres's defaults (``SolverOptions``);
- ``losses``: robust losses (Huber, Cauchy) and their Ceres corrector;
- ``strategy``: ``LevenbergMarquardtStrategy``, which owns the trust-region radius and the
  decrease factor (Ceres's ``levenberg_marquardt_strategy.cc``): the damping of a step, and
  what happens to the radius when a step is accepted or rejected.
"""

from .losses import LOSSES, Loss
from .options import BACKWARD_MODES, BUNDLE_ADJUSTMENT_ONLY, SolverOptions
from .status import CONVERGED, Status
from .strategy import LevenbergMarquardtStrategy

__all__ = [
    "BACKWARD_MODES",
    "BUNDLE_ADJUSTMENT_ONLY",
    "CONVERGED",
    "LOSSES",
    "LevenbergMarquardtStrategy",
    "Loss",
    "SolverOptions",
    "Status",
]
