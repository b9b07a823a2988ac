"""The filter's QP solvers by backend name, for both CLF conditions.

The solvers live in :mod:`sacclf_core.safety.affine` (the continuous condition, a'u + b <= eps)
and :mod:`sacclf_core.safety.sampled` (the sampled condition, a convex quadratic in u); this
module maps ``FilterParams.backend`` to them and re-exports their names.
"""

from __future__ import annotations

from sacclf_core.safety.affine import QPSolution, min_violation, solve_exact, solve_proxsuite
from sacclf_core.safety.sampled import (
    Curvature,
    QuadraticConstraint,
    box_qp,
    solve_sampled_exact,
    solve_sampled_qpsolvers,
)

#: backend -> solver of the continuous condition's QP
SOLVERS = {"exact": solve_exact, "proxsuite": solve_proxsuite}
#: backend -> solver of the sampled condition's QP
SAMPLED_SOLVERS = {"exact": solve_sampled_exact, "proxsuite": solve_sampled_qpsolvers}

__all__ = [
    "SAMPLED_SOLVERS",
    "SOLVERS",
    "Curvature",
    "QPSolution",
    "QuadraticConstraint",
    "box_qp",
    "min_violation",
    "solve_exact",
    "solve_proxsuite",
    "solve_sampled_exact",
    "solve_sampled_qpsolvers",
]
