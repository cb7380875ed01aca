"""The tolerances and trust-region settings of both solvers, with Ceres's defaults."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

#: How a solution's gradient is computed (``docs/differentiable_solvers.md``):
#: ``implicit`` (the implicit function theorem with the full Hessian, exact at a stationary
#: point), ``gauss_newton`` (the same with ``J^T J`` in place of the Hessian: an approximation,
#: theseus's IMPLICIT), ``unroll`` (autograd through the iterations) and ``none`` (an explicit
#: detach: the results carry no gradient).
BACKWARD_MODES = ("implicit", "gauss_newton", "unroll", "none")

#: Options only the bundle adjuster reads (the batched small-problem solver has no Jacobi
#: scaling and no iterative linear solver).
BUNDLE_ADJUSTMENT_ONLY = (
    "jacobi_scaling",
    "max_linear_solver_iterations",
    "eta",
    "residual_reset_period",
    "max_consecutive_invalid_steps",
)

#: The stopping tolerances: 0 disables a test, as in Ceres.
TOLERANCES = ("function_tolerance", "gradient_tolerance", "parameter_tolerance")


@dataclass(frozen=True)
class SolverOptions:
    """Ceres's ``Solver::Options`` that matter here, with its defaults.

    Attributes:
        max_iterations: iterations, accepted or not (Ceres's ``max_num_iterations``).
        function_tolerance: stop when ``|cost - new_cost| <= function_tolerance * cost`` (this and
            the two other tolerances may be 0, which turns the test off, as in Ceres).
        gradient_tolerance: stop when ``max |x - Plus(x, -g)| <= gradient_tolerance``.
        parameter_tolerance: stop when ``|dx| <= parameter_tolerance * (|x| + parameter_tolerance)``.
        initial_trust_region_radius, max_trust_region_radius, min_trust_region_radius: the radius
            starts at the first, never exceeds the second; stop when it falls to the third.
        min_relative_decrease: a step is taken when (actual / model decrease) exceeds it.
        min_diagonal, max_diagonal: bounds of the Levenberg-Marquardt diagonal ``diag(J^T J)``.
        jacobi_scaling: scale the Jacobian's columns by ``1 / (1 + |column|)`` at the start
            (bundle adjustment; Ceres's default).
        max_linear_solver_iterations: PCG iterations per step (iterative Schur).
        eta: the forcing parameter of the PCG's quadratic-model stopping rule.
        residual_reset_period: PCG recomputes its residual from scratch this often.
        max_consecutive_invalid_steps: steps whose linear solve fails or whose model decrease
            is not positive, in a row, before NUMERICAL_FAILURE.
        backward: how the solution's gradient is computed, one of ``BACKWARD_MODES``
            (``"implicit"``: exact by the implicit function theorem; ``"none"``: detached).
    """

    max_iterations: int = 50
    function_tolerance: float = 1e-6
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8
    initial_trust_region_radius: float = 1e4
    max_trust_region_radius: float = 1e16
    min_trust_region_radius: float = 1e-32
    min_relative_decrease: float = 1e-3
    min_diagonal: float = 1e-6
    max_diagonal: float = 1e32
    jacobi_scaling: bool = True
    max_linear_solver_iterations: int = 500
    eta: float = 0.1
    residual_reset_period: int = 10
    max_consecutive_invalid_steps: int = 5
    backward: str = "implicit"

    def check(self, fn: str) -> SolverOptions:
        """Raise a ValueError naming ``fn`` and the option for any bad value; return self."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "backward":
                if value not in BACKWARD_MODES:
                    raise ValueError(f"{fn}: 'backward' must be one of {BACKWARD_MODES}, got {value!r}")
            elif f.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise ValueError(f"{fn}: '{f.name}' must be a bool, got {value!r}")
            elif f.type in ("int", int):
                least = 0 if f.name == "max_iterations" else 1
                if isinstance(value, bool) or not isinstance(value, int) or value < least:
                    kind = "nonnegative" if least == 0 else "positive"
                    raise ValueError(f"{fn}: '{f.name}' must be a {kind} int, got {value!r}")
            elif f.name in TOLERANCES:  # 0 turns the test off, as in Ceres (COLMAP's function_tolerance)
                if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < math.inf:
                    raise ValueError(f"{fn}: '{f.name}' must be a nonnegative number (finite), got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < math.inf:
                raise ValueError(f"{fn}: '{f.name}' must be a positive number (finite), got {value!r}")
        if self.min_diagonal > self.max_diagonal:
            raise ValueError(f"{fn}: 'min_diagonal' {self.min_diagonal} exceeds 'max_diagonal' {self.max_diagonal}")
        return self

    @classmethod
    def merged(
        cls,
        fn: str,
        options: SolverOptions | None,
        overrides: Mapping[str, Any],
        allowed: tuple[str, ...] | None = None,
    ) -> SolverOptions:
        """``options`` (default ``SolverOptions()``) with the keyword ``overrides``, checked.

        Raises a TypeError naming ``fn`` for an ``options`` that is not a ``SolverOptions`` and
        for an override that is not one of ``allowed`` (default: every field).
        """
        if options is None:
            options = cls()
        if not isinstance(options, SolverOptions):
            raise TypeError(f"{fn}: argument 'options' must be a SolverOptions, got {type(options).__name__}")
        names = cls.names() if allowed is None else allowed
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise TypeError(
                f"{fn}: unexpected keyword argument(s) {', '.join(map(repr, unknown))}; the options are {names}"
            )
        return replace(options, **overrides).check(fn)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The option names, for keyword arguments."""
        return tuple(f.name for f in fields(cls))


#: The options both C++ solvers take first, in this order (csrc/refine_kernels.cpp's and
#: csrc/ba_minimizer.cpp's ``Options``; bundle adjustment's add its own after them).
CPP_OPTIONS = (
    "max_iterations",
    "function_tolerance",
    "gradient_tolerance",
    "parameter_tolerance",
    "initial_trust_region_radius",
    "max_trust_region_radius",
    "min_trust_region_radius",
    "min_relative_decrease",
    "min_diagonal",
    "max_diagonal",
)
