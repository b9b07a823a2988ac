"""The CLF-QP safety filter and its gym wrapper."""

from sacclf_core.safety.filter import (
    VIOLATION_ATOL,
    VIOLATION_RTOL,
    CLFQPFilter,
    FilterResult,
    ObserveResult,
)
from sacclf_core.safety.qp import QPSolution, solve_exact, solve_proxsuite

__all__ = [
    "VIOLATION_ATOL",
    "VIOLATION_RTOL",
    "CLFQPFilter",
    "FilterResult",
    "ObserveResult",
    "QPSolution",
    "solve_exact",
    "solve_proxsuite",
]
