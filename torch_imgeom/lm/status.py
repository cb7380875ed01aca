"""Why a problem stopped."""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """Why a problem stopped. The first four after RUNNING are convergence, as in Ceres."""

    RUNNING = 0
    FUNCTION_TOLERANCE = 1
    GRADIENT_TOLERANCE = 2
    PARAMETER_TOLERANCE = 3
    MIN_TRUST_REGION_RADIUS = 4
    MAX_ITERATIONS = 5
    NUMERICAL_FAILURE = 6
    TOO_FEW_RESIDUALS = 7
    POINTS_BEHIND_CAMERA = 8
    SKIPPED = 9


#: The statuses that mean the solver converged.
CONVERGED = (
    Status.FUNCTION_TOLERANCE,
    Status.GRADIENT_TOLERANCE,
    Status.PARAMETER_TOLERANCE,
    Status.MIN_TRUST_REGION_RADIUS,
)
