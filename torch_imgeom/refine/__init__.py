"""Batched nonlinear least squares: B independent small dense problems solved at once.

``levenberg_marquardt`` (``minimizer.py``) is a trust-region Levenberg-Marquardt solver in the
manner of Ceres Solver's ``TrustRegionMinimizer`` with its ``LevenbergMarquardtStrategy``
(``torch_imgeom.lm``, shared with the bundle adjuster of ``torch_imgeom.ba``); every problem of
the batch has its own trust-region radius, convergence tests and status. The problems built on
it: ``refine_pose`` (``pose.py``: seed section 7) and ``refine_homography`` with
``homography_dlt`` (``homography.py``: sections 2 and 8). See ``docs/refine.md``.
"""

from ..lm import Status
from .homography import HomographyResult, homography_dlt, refine_homography
from .minimizer import LMResult, levenberg_marquardt
from .pose import PoseResult, refine_pose

__all__ = [
    "HomographyResult",
    "LMResult",
    "PoseResult",
    "Status",
    "homography_dlt",
    "levenberg_marquardt",
    "refine_homography",
    "refine_pose",
]
