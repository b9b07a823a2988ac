"""What one environment step reports about the CLF (``info["filter"]``), and the violation rule.

Both run wrappers, :class:`~sacclf_core.safety.wrapper.CLFFilterWrapper` (the filter acts) and
:class:`~sacclf_core.safety.monitor.CLFMonitorWrapper` (the same filter only measures), put one
:class:`StepReport` in ``info["filter"]``; the runner, the evaluations, the telemetry and the
dashboard read its attributes. Item access (``report["u"]``) and :meth:`StepReport.as_dict`
remain for code that treats the report as a dict.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Tolerances of the measured CLF-violation test (docs/ARCHITECTURE.md, decision 7): a step violates
#: when V(e_{k+1}) > V(e_k) exp(-eta dt) + VIOLATION_RTOL V(e_k) + VIOLATION_ATOL.
VIOLATION_RTOL = 1e-3
VIOLATION_ATOL = 1e-8


def violates(V: float, V_next: float, eta: float, dt: float) -> bool:
    """Whether the measured V(e_{k+1}) = ``V_next`` broke the decay at rate ``eta`` from ``V`` over ``dt``.

    The one statement of the rule (decision 7); NaN ``V_next`` does not count as a violation here
    (a step that ended the episode is reported as violated by the wrappers).
    """
    return V_next > V * math.exp(-eta * dt) + VIOLATION_RTOL * V + VIOLATION_ATOL


@dataclass(frozen=True, eq=False)
class StepReport:
    """The CLF quantities of one environment step.

    Attributes:
        action_proposed: (m,) the agent's action, normalised to [-1, 1], float32.
        action_applied: (m,) the action the plant received, normalised, float32.
        u_rl: (m,) the proposed command, physical units.
        u: (m,) the applied command, physical units.
        slack: the CLF slack the applied command needed (for the monitor: the slack the QP would
            have had to grant the unfiltered command).
        eta: the decay rate eta(t) of the step, 1/s.
        k_eta: the adaptation gain at the step.
        V: V(e) at the start of the step.
        V_next: V(e) measured after the step (NaN when the step ended the episode).
        vdot_pred: the predicted Vdot = L_fV + L_gV u at the applied command.
        intervened: the CLF constraint moved the command (always False for the monitor).
        violated: the measured V broke the decay rate (:func:`violates`; True when the step ended
            the episode).
        rose: V_next > V (True when V_next is NaN).
        solve_time: the filter's QP time in s (0 for the monitor).
        condition: ``"continuous"`` or ``"sampled"``.
        v_next_pred: V at the nominal prediction of the next state (sampled condition; NaN for
            the continuous one).
        fallback: None, or the fallback of :mod:`sacclf_core.safety.guard` the step took.
        fallback_reason: what failed, when ``fallback`` is set.
        v_next_nominal: V at the nominal model's prediction of the next state (NaN where the step
            ended the episode, and for the monitor); with the learned model ``v_next_pred`` is the
            corrected prediction's.
        margin, model, correction: the condition's tightening (sqrt(V) units), the model it used
            and the size of the learned correction (``FilterResult``'s fields of the same names).
    """

    action_proposed: np.ndarray
    action_applied: np.ndarray
    u_rl: np.ndarray
    u: np.ndarray
    slack: float
    eta: float
    k_eta: float
    V: float
    V_next: float
    vdot_pred: float
    intervened: bool
    violated: bool
    rose: bool
    solve_time: float
    condition: str
    v_next_pred: float = math.nan
    fallback: str | None = None
    fallback_reason: str = ""
    v_next_nominal: float = math.nan
    margin: float = 0.0
    model: str = "nominal"
    correction: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """The report as a plain dict (shallow: arrays are shared)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    # Item access, for code that still reads the report as the dict it used to be.
    def __getitem__(self, key: str) -> Any:
        if key not in _FIELDS:
            raise KeyError(key)
        return getattr(self, key)

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key) if key in _FIELDS else default

    def keys(self) -> tuple[str, ...]:
        return _FIELDS

    def __iter__(self) -> Iterator[str]:
        return iter(_FIELDS)

    def __len__(self) -> int:
        return len(_FIELDS)

    def __contains__(self, key: object) -> bool:
        return key in _FIELDS


_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(StepReport))

__all__ = ["VIOLATION_ATOL", "VIOLATION_RTOL", "StepReport", "violates"]
