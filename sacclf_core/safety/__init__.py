"""The CLF-QP safety filter, its two CLF conditions, their solvers, the step report and the gym wrappers."""

from sacclf_core.safety.affine import QPSolution, solve_exact, solve_proxsuite
from sacclf_core.safety.condition import ContinuousCondition, SampledCondition
from sacclf_core.safety.filter import BatchResult, CLFQPFilter, FilterResult, ObserveResult
from sacclf_core.safety.report import VIOLATION_ATOL, VIOLATION_RTOL, StepReport, violates

__all__ = [
    "VIOLATION_ATOL",
    "VIOLATION_RTOL",
    "BatchResult",
    "CLFQPFilter",
    "ContinuousCondition",
    "FilterResult",
    "ObserveResult",
    "QPSolution",
    "SampledCondition",
    "StepReport",
    "solve_exact",
    "solve_proxsuite",
    "violates",
]
