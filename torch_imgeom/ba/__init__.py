"""Bundle adjustment: cameras and points refined together, Ceres's way, on one or many processes.

``bundle_adjust`` (``adjust.py``) runs Ceres's Levenberg-Marquardt (``minimizer.py``, sharing
the strategy, options and statuses of ``torch_imgeom.lm`` with the batched solver of
``torch_imgeom.refine``) on the Schur complement over the point blocks (``linear.py``), with
pluggable camera models (``cameras.py``), fixed intrinsics, cameras and points
(``problem.py``), and points partitioned over ``torch.distributed`` ranks (``comm.py``).
``synthetic_problem`` makes problems with known truth. See ``docs/bundle_adjustment.md``.
"""

from .adjust import SOLVERS, BundleAdjustmentResult, bundle_adjust, bundle_adjust_bal
from .cameras import BALCamera, CameraModel, ColmapCamera, NormalizedCamera
from .minimizer import IterationSummary
from .synthetic import Truth, synthetic_problem, write_bal

__all__ = [
    "SOLVERS",
    "BALCamera",
    "BundleAdjustmentResult",
    "CameraModel",
    "ColmapCamera",
    "IterationSummary",
    "NormalizedCamera",
    "Truth",
    "bundle_adjust",
    "bundle_adjust_bal",
    "synthetic_problem",
    "write_bal",
]
